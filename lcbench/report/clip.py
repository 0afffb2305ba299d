"""The test-lap clip on the report's page: the GIF a test run logged, read back from MLflow.

The test stage records it (`test.video=true`); the report only downloads it, so it needs
neither the simulator nor the agents.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from mlflow.tracking import MlflowClient

from lcbench import tracking
from lcbench.names import METHOD_LABELS, TEST_LAP_ARTIFACT
from lcbench.report.data import RunData


@dataclass
class Clip:
    path: Path | None
    description: str


def _has_clip(client: MlflowClient, run_id: str) -> bool:
    folder = str(Path(TEST_LAP_ARTIFACT).parent)
    listed = tracking.retry(client.list_artifacts, run_id, folder)
    return any(item.path == TEST_LAP_ARTIFACT for item in listed)


def fetch_clip(data: RunData, method: str, experiment: str, path: Path) -> Clip:
    """The clip of `method`'s test run with the lowest seed (the experiment's first, then any
    experiment's), copied to `path`; a Clip without a path says why there is none."""
    client = MlflowClient(tracking_uri=data.tracking_uri)
    for scope in (experiment, None):
        runs = data.select("test", experiment=scope, method=method).sort_values("seed")
        for run in runs.to_dict("records"):
            if not _has_clip(client, run["run_id"]):
                continue
            with tempfile.TemporaryDirectory() as tmp:
                local = tracking.download_artifact(client, run["run_id"], TEST_LAP_ARTIFACT, tmp)
                path.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(local, path)
            label = METHOD_LABELS.get(method, method)
            return Clip(
                path,
                f"{label}, seed {run['seed']} (test run {run['run_id']}, experiment "
                f"{run['experiment']}, rule filter {run['rules']}): the start of its first test "
                "lap, as the test stage rendered it.",
            )
    return Clip(
        None,
        f"No test-lap clip in MLflow: no FINISHED '{method}' test run logged one "
        "(the test stage logs it with test.video=true; experiment=paper_table sets it).",
    )
