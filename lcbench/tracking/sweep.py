"""A sweep as an MLflow parent run, with its points' runs as children, so the UI groups them.

A sweep run again (resumed after a kill, or repeated to do what is missing) finds its parent
again by a hash of what it sweeps (`sweep_hash`) instead of making another. The parent holds the
sweep's overrides as params and, per session (a metric step each time the sweep runs), how many
of its points finished, were found finished (skipped) or failed, and its wall time. Its stage
tag is `sweep`, so nothing that looks for train or test runs (the stages, the report) finds it;
a point's runs name it in MLflow's `mlflow.parentRunId` tag (`tracking.parent_run_id`).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

from lcbench.names import (
    PARENT_RUN_TAG,
    SWEEP_ENTRY_TAG,
    SWEEP_HASH_TAG,
    SWEEP_POINTS,
    SWEEP_STAGE,
    SWEEP_WALL,
    TAGS,
)
from lcbench.tracking.identity import provenance_tags
from lcbench.tracking.lease import HEARTBEAT_TAG, OWNER_TAG, alive, settle, tag_filter
from lcbench.tracking.run import Run
from lcbench.tracking.store import retry

# Overrides that say where and how a sweep is recorded, not what it sweeps: a sweep rerun with
# another tracking URI spelling or without progress bars is the same sweep.
NOT_SWEPT = ("tracking.", "progress")


def sweep_params(overrides: Iterable[str]) -> dict[str, str]:
    """The sweep's `key=value` overrides as params (a key given again replaces its value, as
    in Hydra), without those of `NOT_SWEPT`."""
    params: dict[str, str] = {}
    for override in overrides:
        key, _, value = override.partition("=")
        bare = key.lstrip("+~")
        if bare == "progress" or bare.startswith("tracking."):
            continue
        params[key] = value
    return dict(sorted(params.items()))


def sweep_hash(entry: str, experiment_name: str, params: dict[str, str]) -> str:
    """What identifies a sweep: the entry point that sweeps (train, evaluate), the experiment
    and the overrides it sweeps."""
    blob = json.dumps(
        {"entry": entry, "experiment": experiment_name, "params": params},
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class SweepRun:
    """The parent run of the sweep this process launches."""

    client: MlflowClient
    run_id: str
    session: int  # how many sessions of this sweep were recorded before this one
    started: float = field(default_factory=time.time)

    @property
    def resumed(self) -> bool:
        return self.session > 0

    def finish(self, counts: dict[str, int], status: str = "FINISHED") -> None:
        """Record this session's point counts and wall time, and end the run with `status`."""
        now = int(time.time() * 1000)
        metrics = [
            Metric(f"sweep/{key}", float(counts.get(key, 0)), now, self.session)
            for key in SWEEP_POINTS
        ]
        metrics.append(Metric(SWEEP_WALL, time.time() - self.started, now, self.session))
        retry(self.client.log_batch, self.run_id, metrics=metrics)
        retry(self.client.set_terminated, self.run_id, status)

    def mark_abandoned_points(self) -> list[str]:
        """Mark KILLED the points' runs left RUNNING by a driver that is gone, and return
        their ids. On a Ctrl-C, joblib in the sweep's process kills its parallel workers at
        once, before their own KeyboardInterrupt can mark their runs KILLED as a point run in
        the sweep's process does. A run whose driver lives (another session of this sweep) is
        left to it; a rerun resumes a RUNNING and a KILLED run the same way."""
        experiment_id = retry(self.client.get_run, self.run_id).info.experiment_id
        running = retry(
            self.client.search_runs,
            [experiment_id],
            filter_string=f"{tag_filter({PARENT_RUN_TAG: self.run_id})}"
            " and attributes.status = 'RUNNING'",
            max_results=1000,
        )
        abandoned = [
            r.info.run_id
            for r in running
            if not alive(r.data.tags.get(OWNER_TAG), r.data.tags.get(HEARTBEAT_TAG))
        ]
        for run_id in abandoned:
            retry(self.client.set_terminated, run_id, "KILLED")
        return abandoned


def _parents(client: MlflowClient, experiment_id: str, identity: dict[str, str]) -> list:
    runs = retry(
        client.search_runs,
        [experiment_id],
        filter_string=tag_filter(identity),
        order_by=["attributes.start_time ASC"],
        max_results=50,
    )
    return sorted(runs, key=lambda r: (r.info.start_time, r.info.run_id))


def _session(client: MlflowClient, run_id: str) -> int:
    return len(retry(client.get_metric_history, run_id, SWEEP_WALL))


def open_sweep_run(
    client: MlflowClient,
    experiment_id: str,
    entry: str,
    experiment_name: str,
    params: dict[str, str],
) -> SweepRun:
    """The sweep's parent run, RUNNING: the one it made before if there is one, else a new one
    holding `params`. Of two identical sweeps started at the same moment the earlier parent is
    kept and the other deleted, so both file their points under one: a new parent looks for
    rivals once every launch that began with it has had `LCBENCH_LEASE_SETTLE_S` to create
    its own, as a new run's lease does (lcbench.tracking.lease)."""
    digest = sweep_hash(entry, experiment_name, params)
    identity = {SWEEP_HASH_TAG: digest, TAGS["stage"]: SWEEP_STAGE}
    found = _parents(client, experiment_id, identity)
    if found:
        run_id = found[0].info.run_id
        retry(client.update_run, run_id, status="RUNNING")
        return SweepRun(client, run_id, _session(client, run_id))
    tags = {
        **identity,
        SWEEP_ENTRY_TAG: entry,
        TAGS["experiment"]: experiment_name,
        **provenance_tags(),
    }
    name = f"{experiment_name}-{entry}-sweep-{digest[:6]}"
    run_id = retry(client.create_run, experiment_id, tags=tags, run_name=name).info.run_id
    time.sleep(settle())
    first = _parents(client, experiment_id, identity)[0].info.run_id
    if first != run_id:  # another launch of this sweep made its parent first
        retry(client.delete_run, run_id)
        return SweepRun(client, first, _session(client, first))
    Run(client, run_id).log_config(params)
    return SweepRun(client, run_id, 0)
