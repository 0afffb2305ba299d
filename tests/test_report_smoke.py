"""End to end: the real train pipeline at smoke scale into a temp store, then the report.

Slow (a minute or two on two cores): three short runs, then a report that must find them,
including the test-lap clip the rule-based DQN test run logged.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _run(args, uri, timeout=900):
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "MLFLOW_TRACKING_URI": uri}
    proc = subprocess.run(
        [sys.executable, "-m", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_report_from_smoke_pipeline(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    for method in ("dqn", "rule_dqn", "keep_lane"):
        _run(
            [
                "pipelines.train",
                "experiment=smoke",
                f"method={method}",
                "seed=0",
                "progress=false",
                f"hydra.run.dir={tmp_path / 'hydra'}",
            ],
            uri,
        )
    out = tmp_path / "report"
    proc = _run(
        [
            "pipelines.report",
            "experiment_name=smoke",
            f"out_dir={out}",
            "bootstrap.n_resamples=500",
        ],
        uri,
    )
    assert "Does rule-based DQN beat DQN?" in proc.stdout
    with open(out / "paper_table.csv", newline="") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("lcbench")
    for method in ("dqn", "rule_dqn", "keep_lane"):
        assert int(rows[method]["n_seeds"]) == 1
        # one seed: the table's numbers are that test run's episodes, reduced
        (test,) = client.search_runs(
            [exp.experiment_id],
            f"tags.`lcbench.method` = '{method}' and tags.`lcbench.stage` = 'test'",
        )

        def episodes(key, run_id=test.info.run_id):
            history = client.get_metric_history(run_id, key)
            return [m.value for m in sorted(history, key=lambda m: m.step)]

        speed, collisions = episodes("test/avg_speed_mph"), episodes("test/collisions")
        assert len(speed) == len(collisions) == 2  # the smoke experiment's test episodes
        safe = sum(1 for c in collisions if c == 0) / len(collisions)
        assert float(rows[method]["avg_speed_mph"]) == pytest.approx(sum(speed) / len(speed))
        assert float(rows[method]["safety_rate"]) == pytest.approx(safe), method
        km = sum(episodes("test/distance_m")) / 1000.0
        assert float(rows[method]["collisions_per_100km"]) == pytest.approx(
            sum(collisions) / km * 100.0
        ), method
    assert int(rows["mobil"]["n_seeds"]) == 0
    with open(out / "ablation_table.csv", newline="") as f:
        ablation = list(csv.DictReader(f))
    assert {(r["reward"], r["rules"]) for r in ablation if int(r["n_seeds"])} == {
        ("paper", "on"),
        ("paper", "off"),
    }
    page = (out / "index.html").read_text()
    # the clip is the GIF rule_dqn's test run logged (the smoke experiment sets test.video)
    (rule_test,) = client.search_runs(
        [exp.experiment_id],
        "tags.`lcbench.method` = 'rule_dqn' and tags.`lcbench.stage` = 'test'",
    )
    assert f"Rule-based DQN, seed 0 (test run {rule_test.info.run_id}" in page
    logged = Path(
        client.download_artifacts(rule_test.info.run_id, "video/test_lap.gif", str(tmp_path))
    )
    assert (out / "figures" / "test_lap.gif").read_bytes() == logged.read_bytes()
    for rel in ("figures/test_lap.gif", "figures/training_curves.png", "paper_table.tex"):
        assert (out / rel).stat().st_size > 0
    _archive_round_trip(tmp_path, uri, out)


def _archive_round_trip(tmp_path, uri, out):
    """Exported to files and imported into a fresh store, the runs give the same report, and a
    sweep point run again against that store is found finished and skipped."""
    archive = tmp_path / "runs"
    _run(["pipelines.archive", "action=export", f"dir={archive}"], uri)
    files = sorted(archive.glob("*.json.gz"))
    assert len(files) == 5  # two train runs (keep_lane does not train) and three test runs
    again = _run(["pipelines.archive", "action=export", f"dir={archive}"], uri)
    assert "exported 0 new run(s)" in again.stdout  # a file, once written, never changes
    fresh = f"sqlite:///{tmp_path / 'fresh.db'}"
    _run(["pipelines.archive", "action=import", f"dir={archive}"], fresh)
    report = tmp_path / "report_fresh"
    _run(
        [
            "pipelines.report",
            "experiment_name=smoke",
            f"out_dir={report}",
            "bootstrap.n_resamples=500",
        ],
        fresh,
    )
    for name in ("paper_table.csv", "paper_table_per_seed.csv", "ablation_table.csv"):
        # the same bytes, run ids too: a rebuilt store names each run by the id it was made with
        assert (report / name).read_text() == (out / name).read_text(), name
    assert (report / "figures" / "test_lap.gif").read_bytes() == (
        out / "figures" / "test_lap.gif"
    ).read_bytes()
    client = MlflowClient(tracking_uri=fresh)
    exp_id = client.get_experiment_by_name("lcbench").experiment_id
    before = len(client.search_runs([exp_id]))
    proc = _run(
        [
            "pipelines.train",
            "experiment=smoke",
            "method=dqn",
            "seed=0",
            "progress=false",
            f"hydra.run.dir={tmp_path / 'hydra'}",
        ],
        fresh,
    )
    assert "already finished; skipped" in proc.stderr + proc.stdout
    assert len(client.search_runs([exp_id])) == before
