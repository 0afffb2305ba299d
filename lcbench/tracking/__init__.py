"""MLflow tracking for lcbench: where the store is, how runs are named, tagged and found again.

Every call to the store goes through `retry`, because parallel jobs writing to one SQLite file
meet "database is locked"; the stages never talk to each other except through what is here.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import random
import re
import subprocess
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterable
from importlib import metadata
from pathlib import Path
from typing import Any, TypeVar

import torch
import yaml
from mlflow.entities import Metric, Param, RunTag
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

T = TypeVar("T")
log = logging.getLogger(__name__)

PROJECT_DIR = Path(__file__).resolve().parents[2]
MAX_METRICS_PER_CALL = 1000
MAX_PARAMS_PER_CALL = 100
CHECKPOINT_SLOTS = ("checkpoints/slot0.pt", "checkpoints/slot1.pt")
Q_NETWORK_ARTIFACT = "model/q_network.pt"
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
# Per-episode metric names, logged as "<stage>/<name>" with step = episode index. The one list
# the stages write and the report reads (docs/contracts.md).
EPISODE_METRICS = {
    "train": (
        "avg_speed_mph",
        "lane_changes",
        "collisions",
        "chain_collisions",
        "return",
        "epsilon",
        "rule_vetoes",
        "decisions",
        "distance_m",
        "updates",
        "loss",
    ),
    "test": (
        "avg_speed_mph",
        "lane_changes",
        "collisions",
        "chain_collisions",
        "rule_vetoes",
        "decisions",
        "distance_m",
        "return",
    ),
}
# Keys that change how a run is executed or recorded but not what it computes.
NOT_HASHED = (
    "tracking",
    "progress",
    "experiment_name",
    "train.test_after",
    "train.checkpoint_every",
    "test",
)


class TrackingError(RuntimeError):
    """The tracking store cannot be used; the message is one line."""


class TrackingLost(TrackingError):
    """The tracking server stopped answering after the run had started talking to it."""


# What requests/urllib3 say, somewhere in MLflow's message, when a server cannot be reached.
UNREACHABLE = (
    "Connection refused",
    "Connection reset",
    "Connection aborted",
    "RemoteDisconnected",
    "timed out",
    "Max retries exceeded",
)


def unreachable_reason(exc: BaseException) -> str | None:
    """A short reason if `exc` says the tracking server could not be reached, else None."""
    text = " ".join(str(e) for e in (exc, exc.__cause__, exc.__context__) if e is not None)
    reason = next((needle for needle in UNREACHABLE if needle in text), None)
    if reason is None:
        return None
    server = re.search(r"https?://[^/\s]+", text)
    return f"{server.group(0)}: {reason}" if server else reason


# ----------------------------------------------------------------------------- the store
def resolve_tracking_uri(configured: str | None = None) -> str:
    """`tracking.uri` if given, else MLFLOW_TRACKING_URI, else `sqlite:///<project>/mlflow.db`."""
    if configured:
        return configured
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{PROJECT_DIR / 'mlflow.db'}"


def retry(fn: Callable[..., T], *args: Any, attempts: int = 8, **kwargs: Any) -> T:
    """Call fn, retrying with jittered exponential backoff while SQLite says it is locked
    (MLflow's own 20 s busy timeout comes first). A server that does not answer, once MLflow's
    HTTP retries (MLFLOW_HTTP_REQUEST_MAX_RETRIES, ...) are spent, is a one-line TrackingLost."""
    for attempt in range(attempts):
        try:
            return fn(*args, **kwargs)
        except Exception as exc:  # MlflowException or the SQLAlchemy error under it
            locked = "database is locked" in str(exc) or "database is busy" in str(exc)
            if not locked or attempt == attempts - 1:
                reason = None if locked else unreachable_reason(exc)
                if reason is not None:
                    raise TrackingLost(f"tracking server stopped answering ({reason})") from exc
                raise
            pause = min(5.0, 0.1 * 2**attempt) * (0.5 + random.random())
            log.warning(
                "tracking store busy (database is locked); retry %d in %.1f s", attempt + 1, pause
            )
            time.sleep(pause)
    raise AssertionError("unreachable")


def connect(uri: str) -> MlflowClient:
    """A client for the store at `uri`, checked to answer; TrackingError if it does not."""
    if uri.startswith(("http://", "https://")):
        try:
            with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=5) as response:
                response.read()
        except (urllib.error.URLError, OSError, ValueError) as exc:
            reason = getattr(exc, "reason", exc)
            raise TrackingError(f"tracking server {uri} is not reachable: {reason}") from None
    try:
        if uri.startswith("sqlite:///"):
            Path(uri.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
        client = retry(MlflowClient, tracking_uri=uri)  # opening the store can meet a lock too
        retry(client.search_experiments, max_results=1)
    except Exception as exc:
        first = str(exc).strip().splitlines()[0].strip() if str(exc).strip() else ""
        raise TrackingError(
            f"tracking store {uri} is not usable: {first or type(exc).__name__}"
        ) from None
    return client


def artifact_root(uri: str) -> str | None:
    """For an embedded SQLite store, artifacts go next to the database file."""
    if uri.startswith("sqlite:///"):
        return (Path(uri.removeprefix("sqlite:///")).resolve().parent / "mlartifacts").as_uri()
    return None


def ensure_experiment(client: MlflowClient, name: str, uri: str) -> str:
    """The experiment's id, creating it once; a parallel creator winning the race is fine."""
    exp = retry(client.get_experiment_by_name, name)
    if exp is not None:
        return exp.experiment_id
    root = artifact_root(uri)
    try:
        location = f"{root}/{name}" if root else None
        return retry(client.create_experiment, name, artifact_location=location)
    except MlflowException:
        exp = retry(client.get_experiment_by_name, name)
        if exp is None:
            raise
        return exp.experiment_id


def prepare_store(uri: str, experiment: str) -> str:
    """Create the store's schema and the experiment once, before parallel jobs start."""
    return ensure_experiment(connect(uri), experiment, uri)


# ----------------------------------------------------------------------------- run identity
def _drop(cfg: dict, dotted: str) -> None:
    *parents, last = dotted.split(".")
    for p in parents:
        cfg = cfg.get(p, {})
    cfg.pop(last, None)


def config_hash(cfg: dict, stage: str = "train") -> str:
    """Hash of what determines a run's results; the test stage also hashes the `test` keys."""
    cfg = json.loads(json.dumps(cfg))
    test = cfg.get("test")
    for key in NOT_HASHED:
        _drop(cfg, key)
    if stage == "test":
        cfg["test"] = {k: v for k, v in (test or {}).items() if k not in ("video", "train_run_id")}
    blob = json.dumps(cfg, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def run_labels(cfg: dict, env_name: str = "custom") -> dict[str, str]:
    return {
        "method": cfg["method"]["name"],
        "reward": cfg["env"]["reward"],
        "rules": "on" if cfg["env"]["rules"]["enabled"] else "off",
        "seed": str(cfg["seed"]),
        "env": env_name,
        "experiment": cfg.get("experiment_name", "adhoc"),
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


def provenance_tags() -> dict[str, str]:
    """Git commit, dirty flag and package versions of the code that produced a run."""
    commit = _git("rev-parse", "HEAD") or "unknown"
    dirty = _git("status", "--porcelain", "--untracked-files=no")
    tags = {
        "lcbench.git_commit": commit,
        "lcbench.git_dirty": "true" if dirty else "false",
        "mlflow.source.git.commit": commit,
    }
    for pkg in PACKAGES:
        try:
            tags[f"lcbench.version.{pkg}"] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            tags[f"lcbench.version.{pkg}"] = "not installed"
    return tags


def run_tags(cfg: dict, labels: dict[str, str], stage: str, **extra: str) -> dict[str, str]:
    tags = {f"lcbench.{k}": v for k, v in labels.items()}
    tags.update(
        {
            "lcbench.stage": stage,
            "lcbench.config_hash": config_hash(cfg, stage),
            **provenance_tags(),
            **{f"lcbench.{k}": v for k, v in extra.items()},
        }
    )
    return tags


def flatten(cfg: dict, prefix: str = "") -> dict[str, str]:
    """The resolved config as dotted params (lists as JSON)."""
    out: dict[str, str] = {}
    for key, value in cfg.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = json.dumps(value) if isinstance(value, (list, dict)) else str(value)
    return out


def find_run(client: MlflowClient, experiment_id: str, tags: dict[str, str]):
    """The newest run carrying all `tags`, or None."""
    query = " and ".join(f"tags.`{k}` = '{v}'" for k, v in tags.items())
    runs = retry(
        client.search_runs,
        [experiment_id],
        filter_string=query,
        order_by=["attributes.start_time DESC"],
        max_results=1,
    )
    return runs[0] if runs else None


# ----------------------------------------------------------------------------- one run
class Run:
    """A run being written: batched metrics, checkpoints in two artifact slots, status."""

    def __init__(self, client: MlflowClient, run_id: str) -> None:
        self.client = client
        self.run_id = run_id
        self.seconds = 0.0  # wall time spent talking to the store, for `make bench`
        self._checkpoints = 0

    def _call(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        t0 = time.perf_counter()
        try:
            return retry(fn, *args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0

    def log_config(self, cfg: dict) -> None:
        """Flattened params (as many calls as MLflow's batch limit needs) and the full YAML."""
        params = [Param(k, v[:6000]) for k, v in flatten(cfg).items()]
        for i in range(0, len(params), MAX_PARAMS_PER_CALL):
            self._call(
                self.client.log_batch, self.run_id, params=params[i : i + MAX_PARAMS_PER_CALL]
            )
        self._call(
            self.client.log_text, self.run_id, yaml.safe_dump(cfg, sort_keys=False), "config.yaml"
        )

    def set_tags(self, tags: dict[str, str]) -> None:
        self._call(self.client.log_batch, self.run_id, tags=[RunTag(k, v) for k, v in tags.items()])

    def log_episodes(self, records: Iterable[dict], prefix: str, keys: Iterable[str]) -> None:
        """One metric per key per episode, step = episode index; whole episodes per call."""
        keys = list(keys)
        now = int(time.time() * 1000)
        batch: list[Metric] = []
        for record in records:
            metrics = [
                Metric(f"{prefix}/{k}", float(record[k]), now, int(record["episode"]))
                for k in keys
                if record.get(k) is not None and record[k] == record[k]  # skip NaN
            ]
            if len(batch) + len(metrics) > MAX_METRICS_PER_CALL:
                self._call(self.client.log_batch, self.run_id, metrics=batch)
                batch = []
            batch += metrics
        if batch:
            self._call(self.client.log_batch, self.run_id, metrics=batch)

    def log_summary(self, values: dict[str, float], step: int = 0) -> None:
        now = int(time.time() * 1000)
        metrics = [Metric(k, float(v), now, step) for k, v in values.items()]
        self._call(self.client.log_batch, self.run_id, metrics=metrics)

    def logged_steps(self, key: str) -> set[int]:
        return {m.step for m in self._call(self.client.get_metric_history, self.run_id, key)}

    def save_checkpoint(self, checkpoint: dict, q_network: dict | None = None) -> None:
        """Write the checkpoint into the older of two slots, so a kill mid-upload leaves the
        other intact; the greedy Q-network goes alongside for the test stage."""
        slot = CHECKPOINT_SLOTS[self._checkpoints % 2]
        self._checkpoints += 1
        self._save(checkpoint, slot)
        if q_network is not None:
            self.save_q_network(q_network)

    def save_q_network(self, q_network: dict) -> None:
        self._save(q_network, Q_NETWORK_ARTIFACT)

    def _save(self, obj: dict, artifact: str) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / Path(artifact).name
            torch.save(obj, path)
            self._call(self.client.log_artifact, self.run_id, str(path), str(Path(artifact).parent))

    def load_checkpoint(self) -> dict | None:
        """The newest checkpoint that loads, or None when the run has none yet."""
        best = None
        with tempfile.TemporaryDirectory() as tmp:
            for i, slot in enumerate(CHECKPOINT_SLOTS):
                try:
                    local = self._call(self.client.download_artifacts, self.run_id, slot, tmp)
                    state = torch.load(local, weights_only=True)
                except TrackingLost:  # not "no checkpoint": starting over would log twice
                    raise
                except Exception:  # missing, truncated by a kill, or not weights only
                    continue
                if best is None or state["episode"] > best[1]["episode"]:
                    best = (i, state)
        if best is None:
            return None
        self._checkpoints = best[0] + 1  # next write goes to the other slot
        return best[1]

    def finish(self, status: str = "FINISHED") -> None:
        self._call(self.client.set_terminated, self.run_id, status)


def start_run(client: MlflowClient, experiment_id: str, name: str, tags: dict[str, str]) -> Run:
    run = retry(client.create_run, experiment_id, tags=tags, run_name=name)
    return Run(client, run.info.run_id)


def resume_run(client: MlflowClient, run_id: str) -> Run:
    retry(client.update_run, run_id, status="RUNNING")
    return Run(client, run_id)


def load_q_network(client: MlflowClient, run_id: str) -> dict:
    """The greedy Q-network's weights of a finished train run (`weights_only=True`)."""
    with tempfile.TemporaryDirectory() as tmp:
        try:
            local = retry(client.download_artifacts, run_id, Q_NETWORK_ARTIFACT, tmp)
        except Exception as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            msg = f"run {run_id} has no checkpoint {Q_NETWORK_ARTIFACT}: {first}"
            raise TrackingError(msg) from None
        try:
            return torch.load(local, weights_only=True)
        except Exception as exc:  # pickle.UnpicklingError for anything but tensors and plain data
            msg = (
                f"run {run_id}: {Q_NETWORK_ARTIFACT} does not load as weights only"
                f" ({type(exc).__name__}); refusing to run code from an artifact"
            )
            raise TrackingError(msg) from None
