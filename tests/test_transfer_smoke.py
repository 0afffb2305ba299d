"""End to end at toy scale: policies trained in highway-env's traffic tested in SUMO's and the
reverse. The smoke_claims sweep's default and sumo worlds train them and test them in their own
traffic, then the smoke_transfer sweep finds those train runs and only tests them in the other
core, into a temp store; the report's transfer section is checked against the runs' episodes
read back from MLflow."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

REPO = Path(__file__).resolve().parents[1]
METHODS = ("dqn", "rule_dqn")
SEEDS = (0, 1)
AWAY = {"default": ("fast", "sumo"), "sumo": ("sumo", "fast")}  # world: (trained in, tested in)

pytestmark = pytest.mark.slow


def _run(args, uri, timeout=1800):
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


def _runs(client, exp_id, stage, experiment=None):
    query = f"tags.`lcbench.stage` = '{stage}'"
    if experiment:
        query += f" and tags.`lcbench.experiment` = '{experiment}'"
    return client.search_runs([exp_id], query, max_results=1000)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    root = tmp_path_factory.mktemp("transfer")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    sweep = ["pipelines.train", "--multirun", "hydra.launcher.n_jobs=2"]
    # the train runs and their tests in their own traffic: the claims smoke's two worlds
    home = ["experiment=smoke_claims", "world=default,sumo", "method=dqn,rule_dqn"]
    _run([*sweep, *home, f"hydra.sweep.dir={root / 'claims'}"], uri)
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.get_experiment_by_name("lcbench").experiment_id
    trained = {r.info.run_id: r.info.end_time for r in _runs(client, exp_id, "train")}
    _run([*sweep, "experiment=smoke_transfer", f"hydra.sweep.dir={root / 'transfer'}"], uri)
    out = root / "report"
    _run(
        [
            "pipelines.report",
            f"out_dir={out}",
            "claims_experiments=[smoke_claims]",
            "claims_worlds=[default,sumo]",
            "transfer_experiments=[smoke_transfer]",
            "bootstrap.n_resamples=500",
            "gif.enabled=false",
        ],
        uri,
    )
    return client, exp_id, trained, out


def test_the_transfer_sweep_tests_the_train_runs_it_finds_in_the_other_core(smoke):
    client, exp_id, trained, _ = smoke
    assert len(trained) == len(AWAY) * len(METHODS) * len(SEEDS)
    now = {r.info.run_id: r.info.end_time for r in _runs(client, exp_id, "train")}
    assert now == trained  # found by their train config hash: none trained again, none resumed
    tests = _runs(client, exp_id, "test", "smoke_transfer")
    assert len(tests) == len(trained)  # one transfer test per train run, nothing else
    tested = set()
    for run in tests:
        tags, params = run.data.tags, run.data.params
        train = client.get_run(tags["lcbench.train_run_id"])
        assert train.info.run_id in trained
        for key in ("lcbench.world", "lcbench.method", "lcbench.seed"):
            assert tags[key] == train.data.tags[key], key
        own, other = AWAY[tags["lcbench.world"]]
        assert tags["lcbench.test_core"] == other and params["test.traffic_core"] == other
        assert params["env.traffic_core"] == own == train.data.params["env.traffic_core"]
        assert client.get_metric_history(run.info.run_id, "test/avg_speed_mph")  # 2 laps
        tested.add(train.info.run_id)
    assert tested == set(trained)


def _episode_mean(client, run_id, metric):
    return np.mean([m.value for m in client.get_metric_history(run_id, f"test/{metric}")])


def test_the_report_pairs_each_transfer_test_with_its_own_traffic_test(smoke):
    client, exp_id, _, out = smoke
    with open(out / "transfer.csv", newline="") as f:
        rows = {(r["world"], r["method"]): r for r in csv.DictReader(f)}
    assert set(rows) == {(w, m) for w in AWAY for m in METHODS}
    home = {
        (r.data.tags["lcbench.train_run_id"]): r.info.run_id
        for r in _runs(client, exp_id, "test", "smoke_claims")
    }
    for (world, method), row in rows.items():
        assert (row["train_core"], row["test_core"]) == AWAY[world]
        assert int(row["n_seeds"]) == len(SEEDS) and row["seeds"] == "0,1"
        away = client.search_runs(
            [exp_id],
            f"tags.`lcbench.world` = '{world}' and tags.`lcbench.method` = '{method}' and "
            "tags.`lcbench.experiment` = 'smoke_transfer'",
        )
        for metric in ("avg_speed_mph", "lane_changes"):
            pairs = [
                (
                    _episode_mean(client, home[r.data.tags["lcbench.train_run_id"]], metric),
                    _episode_mean(client, r.info.run_id, metric),
                )
                for r in away
            ]
            own, other = np.array(pairs).T
            assert float(row[f"{metric}_home"]) == pytest.approx(own.mean()), (world, method)
            assert float(row[f"{metric}_away"]) == pytest.approx(other.mean()), (world, method)
            assert float(row[f"{metric}_delta"]) == pytest.approx((other - own).mean())
    md = (out / "transfer.md").read_text()
    assert "| highway-env | SUMO | default | DQN | 2 |" in md
    assert "| SUMO | highway-env | sumo | Rule-based DQN | 2 |" in md
    assert "Transfer between simulators" in (out / "index.html").read_text()
