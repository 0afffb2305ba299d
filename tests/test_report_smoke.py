"""End to end: the real train pipeline at smoke scale into a temp store, then the report.

Slow (a minute or two on two cores): three short runs, then a report that must find them,
including a real rule-based DQN policy for the test-lap clip (not the fallback).
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not (REPO / "pipelines" / "train.py").exists(), reason="pipelines.train not present"
    ),
]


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
            "gif.seconds=5",
            "bootstrap.n_resamples=500",
        ],
        uri,
    )
    assert "Does rule-based DQN beat DQN?" in proc.stdout
    with open(out / "paper_table.csv", newline="") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    for method in ("dqn", "rule_dqn", "keep_lane"):
        assert int(rows[method]["n_seeds"]) == 1
        assert 0.0 < float(rows[method]["avg_speed_mph"]) <= 50.0
        assert 0.0 <= float(rows[method]["safety_rate"]) <= 1.0
    assert int(rows["mobil"]["n_seeds"]) == 0
    with open(out / "ablation_table.csv", newline="") as f:
        ablation = list(csv.DictReader(f))
    assert {(r["reward"], r["rules"]) for r in ablation if int(r["n_seeds"])} == {
        ("paper", "on"),
        ("paper", "off"),
    }
    page = (out / "index.html").read_text()
    assert "FALLBACK" not in page and "Greedy policy of rule_dqn training run" in page
    for rel in ("figures/test_lap.gif", "figures/training_curves.png", "paper_table.tex"):
        assert (out / rel).stat().st_size > 0
