"""One MLflow run being written or read: params, batched metrics, artifacts, checkpoints."""

from __future__ import annotations

import pickle
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

import torch
import yaml
from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient

from lcbench.errors import first_line
from lcbench.names import CHECKPOINT_SLOTS, CONFIG_ARTIFACT, Q_NETWORK_ARTIFACT
from lcbench.tracking.identity import flatten
from lcbench.tracking.lease import (
    RESTARTED_BY_TAG,
    Lease,
    claim_existing,
    claim_settled,
    owner_tags,
    settle,
    tag_filter,
)
from lcbench.tracking.store import TrackingError, TrackingLost, retry

T = TypeVar("T")
MAX_METRICS_PER_CALL = 1000
MAX_PARAMS_PER_CALL = 100
MAX_PARAM_LENGTH = 6000


class Run:
    """A run being written: batched metrics, checkpoints in two artifact slots, status."""

    def __init__(self, client: MlflowClient, run_id: str, lease: Lease | None = None) -> None:
        self.client = client
        self.run_id = run_id
        self.lease = lease  # this process's hold on the run (lcbench.tracking.lease)
        self.seconds = 0.0  # wall time spent talking to the store, for `make bench`
        self._checkpoints = 0
        # what load_checkpoint found: the slot it used and what was wrong with the others
        self.checkpoint_slot: str | None = None
        self.checkpoint_problems: dict[str, str] = {}

    def check_lease(self) -> None:
        """LeaseLost (one line) if another process has taken this run over."""
        if self.lease is not None:
            self.lease.check()

    def release(self) -> None:
        """Stop holding the run (its status stays as it is)."""
        if self.lease is not None:
            self.lease.release()

    def resume(self) -> None:
        """Mark the run RUNNING again (a resumed training run)."""
        self._call(self.client.update_run, self.run_id, status="RUNNING")

    def _call(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        t0 = time.perf_counter()
        try:
            return retry(fn, *args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0

    def log_config(self, config: dict) -> None:
        """Flattened params (as many calls as MLflow's batch limit needs) and the full YAML."""
        params = [Param(k, v[:MAX_PARAM_LENGTH]) for k, v in flatten(config).items()]
        for i in range(0, len(params), MAX_PARAMS_PER_CALL):
            self._call(
                self.client.log_batch, self.run_id, params=params[i : i + MAX_PARAMS_PER_CALL]
            )
        self.log_text(yaml.safe_dump(config, sort_keys=False), CONFIG_ARTIFACT)

    def log_text(self, text: str, artifact_file: str) -> None:
        self._call(self.client.log_text, self.run_id, text, artifact_file)

    def log_artifact(self, local_path: str | Path, artifact_dir: str | None = None) -> None:
        """Upload a local file into the run's artifacts (under `artifact_dir`)."""
        self._call(self.client.log_artifact, self.run_id, str(local_path), artifact_dir)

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
            self.log_artifact(path, str(Path(artifact).parent))

    def load_checkpoint(self) -> dict | None:
        """The newest checkpoint that loads, or None when no slot does. Sets `checkpoint_slot`
        (the slot used) and `checkpoint_problems` (slot: why it was not used) for the caller to
        say, e.g. a slot truncated by a kill or one that does not load as weights only."""
        best = None
        self.checkpoint_slot, self.checkpoint_problems = None, {}
        folder = str(Path(CHECKPOINT_SLOTS[0]).parent)
        stored = {a.path for a in self._call(self.client.list_artifacts, self.run_id, folder)}
        with tempfile.TemporaryDirectory() as tmp:
            for i, slot in enumerate(CHECKPOINT_SLOTS):
                if slot not in stored:
                    continue
                try:
                    local = self._call(self.client.download_artifacts, self.run_id, slot, tmp)
                    state = torch.load(local, weights_only=True)
                    episode = int(state["episode"])
                except TrackingError:  # not "no checkpoint": starting over would log twice
                    raise
                except Exception as exc:  # truncated by a kill, or not weights only
                    self.checkpoint_problems[slot] = _load_problem(exc)
                    continue
                if best is None or episode > best[1]["episode"]:
                    best = (i, state)
        if best is None:
            return None
        self._checkpoints = best[0] + 1  # next write goes to the other slot
        self.checkpoint_slot = CHECKPOINT_SLOTS[best[0]]
        return best[1]

    def finish(self, status: str = "FINISHED") -> None:
        """End the run with `status`, unless another process has taken it over (then its
        status is that process's to set)."""
        try:
            if self.lease is None or self.lease.lost is None:
                self._call(self.client.set_terminated, self.run_id, status)
        finally:
            self.release()

    def mark_restarted(self, by: str) -> None:
        """The run is given up for `by` (a new run): FAILED, tagged with who restarted it."""
        self.set_tags({RESTARTED_BY_TAG: by})
        self.finish("FAILED")


def _load_problem(exc: BaseException) -> str:
    """Why an artifact did not load, in a few words: refused (it would run code) or damaged."""
    if isinstance(exc, pickle.UnpicklingError) and "Weights only load failed" in str(exc):
        return "refused: does not load as weights only"
    return f"damaged ({type(exc).__name__}: {first_line(exc)[:120]})"


def find_run(client: MlflowClient, experiment_id: str, tags: dict[str, str]):
    """The newest run carrying all `tags`, or None."""
    query = tag_filter(tags)
    runs = retry(
        client.search_runs,
        [experiment_id],
        filter_string=query,
        order_by=["attributes.start_time DESC"],
        max_results=1,
    )
    return runs[0] if runs else None


def start_run(client: MlflowClient, experiment_id: str, name: str, tags: dict[str, str]) -> Run:
    run = retry(client.create_run, experiment_id, tags=tags, run_name=name)
    return Run(client, run.info.run_id)


def resume_run(client: MlflowClient, run_id: str, lease: Lease | None = None) -> Run:
    retry(client.update_run, run_id, status="RUNNING")
    return Run(client, run_id, lease)


def start_owned_run(
    client: MlflowClient,
    experiment_id: str,
    name: str,
    tags: dict[str, str],
    identity: dict[str, str],
) -> Run | str:
    """A new run owned by this process, or the one-line reason why not: another process
    started the same run (same `identity`) at the same moment and won (ours is deleted)."""
    return start_owned_runs(client, experiment_id, [(name, tags, identity)])[0]


def start_owned_runs(
    client: MlflowClient,
    experiment_id: str,
    specs: list[tuple[str, dict, dict]],
    finished_wins: bool = True,
) -> list[Run | str]:
    """`start_owned_run` for several runs (name, tags, identity) at once: all are created, then
    one wait lets rivals' runs show before each is claimed (not one wait per run). With
    `finished_wins` (the caller skips finished runs) a rival's run that finished meanwhile
    wins as a running one does (`claim_settled`)."""
    if not specs:
        return []
    created = [
        retry(client.create_run, experiment_id, tags={**tags, **owner_tags()}, run_name=name)
        for name, tags, _ in specs
    ]
    time.sleep(settle())
    out: list[Run | str] = []
    for run, (_, _, identity) in zip(created, specs, strict=True):
        claim = claim_settled(client, experiment_id, identity, run.info.run_id, finished_wins)
        out.append(claim if isinstance(claim, str) else Run(client, run.info.run_id, claim))
    return out


def claim_run(client: MlflowClient, run) -> Run | str:
    """An existing run (an MLflow Run) held by this process, or the one-line reason why not:
    another live process drives it. Its status is not changed (`Run.resume` does that)."""
    claim = claim_existing(client, run)
    if isinstance(claim, str):
        return claim
    return Run(client, run.info.run_id, claim)


def download_artifact(
    client: MlflowClient, run_id: str, artifact: str, dst: str | Path, what: str = "artifact"
) -> Path:
    """A run's artifact, downloaded into `dst`; TrackingError (one line) if it cannot be."""
    try:
        return Path(retry(client.download_artifacts, run_id, artifact, str(dst)))
    except TrackingLost:
        raise
    except Exception as exc:
        raise TrackingError(f"run {run_id} has no {what} {artifact}: {first_line(exc)}") from None


def load_q_network(client: MlflowClient, run_id: str) -> dict:
    """The greedy Q-network's weights of a finished train run (`weights_only=True`)."""
    with tempfile.TemporaryDirectory() as tmp:
        local = download_artifact(client, run_id, Q_NETWORK_ARTIFACT, tmp, what="checkpoint")
        return read_q_network(local, f"run {run_id}: {Q_NETWORK_ARTIFACT}")


def read_q_network(path: str | Path, what: str) -> dict:
    """A Q-network's weights from a local file (`weights_only=True`): the run's artifact or the
    data of its MLflow Model. TrackingError, one line starting with `what`, if it is damaged or
    would run code when unpickled."""
    try:
        return torch.load(path, weights_only=True)
    except Exception as exc:  # pickle.UnpicklingError for anything but tensors and plain data
        problem = _load_problem(exc)
        if problem.startswith("refused"):
            msg = (
                f"{what} does not load as weights only ({type(exc).__name__}); refusing to run"
                " code from an artifact"
            )
        else:
            msg = f"{what} is {problem}"
        raise TrackingError(msg) from None
