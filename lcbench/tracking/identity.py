"""A run's identity: the hash that finds it again, its labels, name, tags and params."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
from importlib import metadata

from lcbench import semantics
from lcbench.config import Config, transfer_core
from lcbench.env.config import acting_values
from lcbench.names import (
    GIT_COMMIT_TAG,
    GIT_DIRTY_TAG,
    LEARNING_METHODS,
    PARENT_RUN_TAG,
    SEMANTICS_TAG,
    TAG_PREFIX,
    TAGS,
    VERSION_TAG_PREFIX,
)
from lcbench.tracking.store import PROJECT_DIR

PACKAGES = (
    "lcbench",
    "torch",
    "torchrl",
    "tensordict",
    "mlflow",
    "gymnasium",
    "highway-env",
    "hydra-core",
    "numpy",
)
# Keys that change how a run is executed or recorded but not what it computes.
NOT_HASHED = (
    "seeds",  # how seeds are grouped into jobs: a run's results do not depend on it
    "pool",  # nor on which configurations share its job
    "tracking",
    "progress",
    "experiment_name",
    "world_name",  # a label: the world's options themselves are hashed
    "train.test_after",
    "train.checkpoint_every",
    "train.restart",  # what to do with a run that has no usable checkpoint
    "test",
)
# Test keys that change what is recorded beside a test run's metrics, not the metrics.
TEST_NOT_HASHED = ("video", "video_seconds", "video_fps", "train_run_id")


def as_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


def _drop(cfg: dict, dotted: str) -> None:
    *parents, last = dotted.split(".")
    for p in parents:
        cfg = cfg.get(p, {})
    cfg.pop(last, None)


def semantics_of(cfg: Config) -> dict[str, int]:
    """The semantics versions a run of this config depends on (`lcbench.semantics`)."""
    versions = {"env": semantics.ENV}
    if cfg.method.name in LEARNING_METHODS:
        versions["learner"] = semantics.LEARNER
    return versions


def config_hash(cfg: Config, stage: str = "train") -> str:
    """Hash of what determines a run's results: the config's computing keys and the semantics
    versions of the code; the test stage also hashes the `test` keys (`traffic_core` only for a
    transfer test: a test in the training core hashes as before the key existed). The rule
    filter's own keys go in at their defaults when it is off (`acting_values`)."""
    values = as_dict(cfg)
    test = values["test"]
    for key in NOT_HASHED:
        _drop(values, key)
    if stage == "test":
        values["test"] = {k: v for k, v in test.items() if k not in TEST_NOT_HASHED}
        values["test"].pop("traffic_core", None)
        if transfer_core(cfg) is not None:
            values["test"]["traffic_core"] = transfer_core(cfg)
    if values.get("device", "cpu") == "cpu":  # the default: hashed as before the key existed
        values.pop("device", None)
    if values["agent"].get("precision") == "float32":  # likewise
        values["agent"].pop("precision")
    if values["agent"].get("kernels") == "reference":  # likewise
        values["agent"].pop("kernels")
    values["env"] = acting_values(values["env"])  # options that cannot act are not hashed
    values["semantics"] = semantics_of(cfg)
    blob = json.dumps(values, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def identity_tags(cfg: Config, stage: str) -> dict[str, str]:
    """The tags a stage's run is found again by."""
    return {TAGS["config_hash"]: config_hash(cfg, stage), TAGS["stage"]: stage}


def run_labels(cfg: Config, env_name: str = "custom") -> dict[str, str]:
    return {
        "method": cfg.method.name,
        "reward": cfg.env.reward,
        "rules": "on" if cfg.env.rules.enabled else "off",
        "seed": str(cfg.seed),
        "env": env_name,
        "experiment": cfg.experiment_name,
        "world": cfg.world_name,
    }


def run_name(labels: dict[str, str], stage: str) -> str:
    return (
        f"{labels['method']}-{labels['reward']}-rules_{labels['rules']}-s{labels['seed']}-{stage}"
    )


def _git(*args: str) -> str:
    try:
        out = subprocess.run(
            ["git", *args], cwd=PROJECT_DIR, capture_output=True, text=True, timeout=10
        )
        return out.stdout.strip() if out.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


def current_commit() -> str:
    return _git("rev-parse", "HEAD") or "unknown"


def provenance_tags() -> dict[str, str]:
    """Git commit, dirty flag and package versions of the code that produced a run, and the
    kind of CPU it computed on."""
    commit = current_commit()
    dirty = _git("status", "--porcelain", "--untracked-files=no")
    tags = {
        GIT_COMMIT_TAG: commit,
        GIT_DIRTY_TAG: "true" if dirty else "false",
        "mlflow.source.git.commit": commit,
        TAGS["cpu"]: semantics.cpu_kind(),
    }
    for pkg in PACKAGES:
        try:
            tags[f"{VERSION_TAG_PREFIX}{pkg}"] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            tags[f"{VERSION_TAG_PREFIX}{pkg}"] = "not installed"
    return tags


def run_tags(cfg: Config, labels: dict[str, str], stage: str, **extra: str) -> dict[str, str]:
    tags = {f"{TAG_PREFIX}{k}": v for k, v in labels.items()}
    tags.update(
        {
            **identity_tags(cfg, stage),
            SEMANTICS_TAG: ",".join(f"{k}={v}" for k, v in semantics_of(cfg).items()),
            **provenance_tags(),
            **{f"{TAG_PREFIX}{k}": v for k, v in extra.items()},
        }
    )
    if cfg.tracking.parent_run_id:  # a sweep's point: the MLflow UI nests it under the sweep
        tags[PARENT_RUN_TAG] = cfg.tracking.parent_run_id
    return tags


def flatten(values: dict, prefix: str = "") -> dict[str, str]:
    """A nested mapping (the resolved config) as dotted params (lists as JSON)."""
    out: dict[str, str] = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = json.dumps(value) if isinstance(value, (list, dict)) else str(value)
    return out
