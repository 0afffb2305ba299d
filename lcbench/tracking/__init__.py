"""MLflow for lcbench: the store (`store`), a run's identity (`identity`), a run (`run`).

The stages never talk to each other except through what is here.
"""

from lcbench.tracking.identity import (
    NOT_HASHED,
    PACKAGES,
    config_hash,
    current_commit,
    flatten,
    identity_tags,
    provenance_tags,
    run_labels,
    run_name,
    run_tags,
    semantics_of,
)
from lcbench.tracking.lease import RESTARTED_BY_TAG, LeaseLost
from lcbench.tracking.run import (
    Run,
    claim_run,
    download_artifact,
    find_run,
    load_q_network,
    read_q_network,
    resume_run,
    start_owned_run,
    start_run,
)
from lcbench.tracking.store import (
    PROJECT_DIR,
    StoreRefused,
    TrackingError,
    TrackingLost,
    artifact_root,
    connect,
    ensure_experiment,
    prepare_store,
    resolve_tracking_uri,
    retry,
    unreachable_reason,
)

__all__ = [
    "RESTARTED_BY_TAG",
    "NOT_HASHED",
    "PACKAGES",
    "PROJECT_DIR",
    "LeaseLost",
    "Run",
    "StoreRefused",
    "TrackingError",
    "TrackingLost",
    "artifact_root",
    "claim_run",
    "config_hash",
    "connect",
    "current_commit",
    "download_artifact",
    "ensure_experiment",
    "find_run",
    "flatten",
    "identity_tags",
    "load_q_network",
    "prepare_store",
    "provenance_tags",
    "read_q_network",
    "resolve_tracking_uri",
    "resume_run",
    "retry",
    "run_labels",
    "run_name",
    "run_tags",
    "semantics_of",
    "start_owned_run",
    "start_run",
    "unreachable_reason",
]
