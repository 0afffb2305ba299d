"""Finished runs as files a repository can hold, and back into a store.

A training sweep's results live in an MLflow store on the machine that ran it; a clone has
only what is committed. `export_runs` writes every FINISHED train and test run (its tags,
params and metric histories, and small artifacts such as the test-lap clip) as one gzipped
JSON file per run, named by its config hash and stage, so a file never changes once written
and a new run only adds one. `import_runs` recreates the runs a store lacks (found by config
hash and stage, as the stages find runs), so the report reads them and a sweep skips them:
`make reproduce` resumes from what is committed. Checkpoints and Q-networks are not archived
(a finished run needs neither), so an imported train run cannot be tested again.
"""

from __future__ import annotations

import base64
import gzip
import json
import logging
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

from lcbench.names import ARCHIVE_ARTIFACTS, IMPORTED_TAG, TAGS
from lcbench.tracking.store import ensure_experiment, retry, search_all

log = logging.getLogger(__name__)

FORMAT = 1
STAGES = ("train", "test")
MAX_ARTIFACT_BYTES = 4_000_000  # a clip; nothing bigger goes into a repository
_BATCH = 900  # MLflow takes at most 1000 metrics per log_batch


@dataclass
class ArchiveConfig:
    """`python -m pipelines.archive`: export the store's finished runs, or import them."""

    action: str = "export"  # export | import
    dir: str = "results/runs"  # relative to the project, or absolute
    tracking_uri: str | None = None  # None: $MLFLOW_TRACKING_URI, else the project's mlflow.db
    experiment: str = "lcbench"  # the MLflow experiment the runs live in
    lcbench_experiments: list[str] = field(default_factory=list)  # [] = every sweep's runs


def _file_name(tags: dict[str, str]) -> str:
    return f"{tags[TAGS['config_hash']]}-{tags[TAGS['stage']]}.json.gz"


def _finished_runs(client: MlflowClient, experiment_id: str, stage: str) -> list:
    query = f"tags.`{TAGS['stage']}` = '{stage}' and attributes.status = 'FINISHED'"
    return search_all(client, [experiment_id], query)


def _artifacts(client: MlflowClient, run_id: str) -> dict[str, str]:
    """The run's small archived artifacts (ARCHIVE_ARTIFACTS folders), base64."""
    out = {}
    for folder in ARCHIVE_ARTIFACTS:
        for info in retry(client.list_artifacts, run_id, folder):
            if info.is_dir or (info.file_size or 0) > MAX_ARTIFACT_BYTES:
                continue
            local = retry(client.download_artifacts, run_id, info.path)
            out[info.path] = base64.b64encode(Path(local).read_bytes()).decode()
    return out


def export_runs(client: MlflowClient, experiment: str, out_dir: Path, experiments=()) -> list[Path]:
    """Write each FINISHED train and test run not yet in `out_dir`; the files written. The
    newest run of a config hash and stage wins, as in the report."""
    exp = retry(client.get_experiment_by_name, experiment)
    if exp is None:
        return []
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for stage in STAGES:
        newest: dict[str, object] = {}
        for run in sorted(_finished_runs(client, exp.experiment_id, stage), key=_start):
            tags = run.data.tags
            if TAGS["config_hash"] not in tags or tags.get(IMPORTED_TAG):
                continue  # not a stage's run, or already from an archive
            if experiments and tags.get(TAGS["experiment"]) not in experiments:
                continue
            newest[_file_name(tags)] = run
        for name, run in sorted(newest.items()):
            path = out_dir / name
            if path.exists():
                continue
            record = _record(client, run)
            with gzip.open(path, "wt", encoding="utf-8") as f:
                json.dump(record, f, sort_keys=True, separators=(",", ":"))
            written.append(path)
    return written


def _start(run) -> int:
    return run.info.start_time or 0


def _record(client: MlflowClient, run) -> dict:
    rid = run.info.run_id
    metrics = {}
    for key in sorted(run.data.metrics):
        history = retry(client.get_metric_history, rid, key)
        metrics[key] = [[m.step, m.value, m.timestamp] for m in history]
    return {
        "format": FORMAT,
        "run_id": rid,
        "run_name": run.info.run_name,
        "start_time": run.info.start_time,
        "end_time": run.info.end_time,
        "tags": {k: v for k, v in run.data.tags.items() if not k.startswith("mlflow.")},
        "params": dict(run.data.params),
        "metrics": metrics,
        "artifacts": _artifacts(client, rid),
    }


def read_archive(path: Path) -> dict:
    with gzip.open(path, "rt", encoding="utf-8") as f:
        record = json.load(f)
    if record.get("format") != FORMAT:
        raise ValueError(f"{path}: archive format {record.get('format')!r}, expected {FORMAT}")
    return record


def import_runs(client: MlflowClient, uri: str, experiment: str, archive_dir: Path) -> list[str]:
    """Create the archived runs the store does not hold (by config hash and stage); their new
    run ids. Train runs first, so test runs point at their train run in this store."""
    records = [read_archive(p) for p in sorted(archive_dir.glob("*.json.gz"))]
    if not records:
        return []
    exp_id = ensure_experiment(client, experiment, uri)
    have = {
        stage: {r.data.tags.get(TAGS["config_hash"]) for r in _finished_runs(client, exp_id, stage)}
        for stage in STAGES
    }
    new_ids: dict[str, str] = {}  # archived run id -> its run in this store
    created = []
    for stage in STAGES:
        for record in records:
            tags = record["tags"]
            if tags.get(TAGS["stage"]) != stage:
                continue
            if tags.get(TAGS["config_hash"]) in have[stage]:
                continue
            rid = _create(client, exp_id, record, new_ids)
            new_ids[record["run_id"]] = rid
            created.append(rid)
    return created


def _create(client: MlflowClient, exp_id: str, record: dict, new_ids: dict[str, str]) -> str:
    tags = dict(record["tags"])
    tags[IMPORTED_TAG] = record["run_id"]
    train_id = tags.get(TAGS["train_run_id"])
    if train_id in new_ids:
        tags[TAGS["train_run_id"]] = new_ids[train_id]
    run = retry(
        client.create_run,
        exp_id,
        start_time=record["start_time"],
        tags=tags,
        run_name=record["run_name"],
    )
    rid = run.info.run_id
    params = [Param(k, v) for k, v in record["params"].items()]
    metrics = [
        Metric(key, value, timestamp, step)
        for key, points in record["metrics"].items()
        for step, value, timestamp in points
    ]
    for i in range(0, max(len(params), 1), 100):
        retry(client.log_batch, rid, params=params[i : i + 100])
    for i in range(0, len(metrics), _BATCH):
        retry(client.log_batch, rid, metrics=metrics[i : i + _BATCH])
    for path, blob in record["artifacts"].items():
        _log_bytes(client, rid, path, base64.b64decode(blob))
    retry(client.set_terminated, rid, "FINISHED", end_time=record["end_time"])
    return rid


def _log_bytes(client: MlflowClient, run_id: str, path: str, data: bytes) -> None:
    folder, _, name = path.rpartition("/")
    with tempfile.TemporaryDirectory() as tmp:
        local = Path(tmp) / name
        local.write_bytes(data)
        retry(client.log_artifact, run_id, str(local), folder or None)
