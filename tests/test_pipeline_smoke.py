"""End to end: the smoke sweep trains and tests every method into a temp SQLite store.

One `--multirun experiment=smoke` (two joblib workers) and one `pipelines.evaluate`; then every
contract metric is looked up in MLflow.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from mlflow.tracking import MlflowClient
from test_policy_model import spread

from lcbench import tracking
from lcbench.env import LaneChangeEnv
from lcbench.stages import load_greedy_policy

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow

TRAIN_METRICS = [
    "train/avg_speed_mph",
    "train/lane_changes",
    "train/collisions",
    "train/return",
    "train/epsilon",
    "train/rule_vetoes",
    "train/decisions",
    "train/chain_collisions",
    "train/distance_m",
]
TEST_METRICS = [
    "test/avg_speed_mph",
    "test/lane_changes",
    "test/collisions",
    "test/chain_collisions",
    "test/distance_m",
    "test/return",
    "test/rule_vetoes",
    "test/decisions",
]
SUMMARIES = ["test/safety_rate", "test/mean_avg_speed_mph", "test/mean_lane_changes"]
METHODS = ["dqn", "rule_dqn", "rules_only", "keep_lane", "mobil"]


def _q_values(state: dict, obs: dict) -> torch.Tensor:
    """docs/paper.md's network written out with plain convolutions on the checkpoint's weights: not
    the network class's own forward (unfolded windows) and not TorchRL's actor."""

    def w(name: str) -> torch.Tensor:
        return state[f"module.0.module.{name}"]

    x = torch.as_tensor(obs["grid"], dtype=torch.float32)[None, None]  # 1 x 1 x 45 x 3
    for conv in ("conv.0", "conv.2", "conv.4"):
        x = F.relu(F.conv2d(x, w(f"{conv}.weight"), w(f"{conv}.bias")))
    x = torch.cat([x.flatten(1), torch.as_tensor(obs["ego"], dtype=torch.float32)[None]], dim=1)
    for dense in ("head.0", "head.2"):
        x = F.relu(F.linear(x, w(f"{dense}.weight"), w(f"{dense}.bias")))
    return F.linear(x, w("head.4.weight"), w("head.4.bias"))[0]


def _observations(n: int = 25) -> list[dict]:
    """Real observations of a short lap, under random actions."""
    env = LaneChangeEnv(config={"lap_length_m": 300.0})
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    out = [obs]
    while len(out) < n:
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(3)))
        out.append(obs)
        if terminated or truncated:
            obs, _ = env.reset(seed=len(out))
    env.close()
    return out


def _run(module: str, *args: str, uri: str, cwd: Path) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=REPO,
        env={**os.environ, "MLFLOW_TRACKING_URI": uri},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc


def test_smoke_sweep_logs_every_contract_metric(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    _run(
        "pipelines.train",
        "--multirun",
        "experiment=smoke",
        "seed=0",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        uri=uri,
        cwd=tmp_path,
    )
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("lcbench")
    points = "tags.`lcbench.stage` != 'sweep'"  # the sweep's own run is not a point's
    runs = client.search_runs([exp.experiment_id], points, max_results=100)
    assert all(r.info.status == "FINISHED" for r in runs)
    far = spread()  # where a smoke policy's greedy actions differ (on the env's: one action)
    observations = _observations() + [
        {"grid": g, "ego": e} for g, e in zip(far["grid"], far["ego"], strict=True)
    ]
    by = {(r.data.tags["lcbench.method"], r.data.tags["lcbench.stage"]): r for r in runs}
    assert sorted(by) == sorted(
        [(m, "test") for m in METHODS] + [("dqn", "train"), ("rule_dqn", "train")]
    )
    for method in ("dqn", "rule_dqn"):
        train = by[(method, "train")]
        assert train.data.tags["lcbench.rules"] == ("on" if method == "rule_dqn" else "off")
        assert train.data.tags["lcbench.experiment"] == "smoke"
        for key in TRAIN_METRICS:
            assert [m.step for m in client.get_metric_history(train.info.run_id, key)] == [0, 1]
        artifacts = {a.path for a in client.list_artifacts(train.info.run_id)}
        assert {"config.yaml", "checkpoints", "model"} <= artifacts
        assert by[(method, "test")].data.tags["lcbench.train_run_id"] == train.info.run_id
        policy = load_greedy_policy(train.info.run_id, uri)  # what other stages use
        state = tracking.load_q_network(client, train.info.run_id)
        greedy = []
        for obs in observations:
            q = _q_values(state, obs)
            greedy.append(int(torch.argmax(q)))
            assert policy(obs) == greedy[-1], (method, q)
        assert set(greedy) == {0, 1, 2}, method  # a loader answering one action fails
    for method in METHODS:
        test = by[(method, "test")]
        episodes = {}
        for key in TEST_METRICS:
            history = sorted(client.get_metric_history(test.info.run_id, key), key=lambda m: m.step)
            assert [m.step for m in history] == [0, 1]
            episodes[key] = [m.value for m in history]
        # the summaries are the run's own episodes reduced: the share of test episodes without a
        # collision, and the means over them
        collisions = episodes["test/collisions"]
        summaries = test.data.metrics
        assert set(SUMMARIES) <= set(summaries)
        assert summaries["test/safety_rate"] == pytest.approx(
            sum(1 for c in collisions if c == 0) / len(collisions)
        ), method
        for summary, key in (
            ("test/mean_avg_speed_mph", "test/avg_speed_mph"),
            ("test/mean_lane_changes", "test/lane_changes"),
        ):
            assert summaries[summary] == pytest.approx(np.mean(episodes[key])), (method, summary)
    assert by[("keep_lane", "test")].data.metrics["test/mean_lane_changes"] == 0

    # the test stage alone, on the finished train run, with more test episodes
    _run(
        "pipelines.evaluate",
        "experiment=smoke",
        "method=rule_dqn",
        "seed=0",
        "test.episodes=3",
        f"hydra.run.dir={tmp_path / 'eval'}",
        uri=uri,
        cwd=tmp_path,
    )
    tests = client.search_runs(
        [exp.experiment_id],
        "tags.`lcbench.method` = 'rule_dqn' and tags.`lcbench.stage` = 'test'",
    )
    assert len(tests) == 2
    newest = max(tests, key=lambda r: r.info.start_time)
    assert len(client.get_metric_history(newest.info.run_id, "test/lane_changes")) == 3
    assert newest.data.tags["lcbench.train_run_id"] == by[("rule_dqn", "train")].info.run_id

    # repeating the sweep finds every run finished and starts none
    _run(
        "pipelines.train",
        "--multirun",
        "experiment=smoke",
        "seed=0",
        f"hydra.sweep.dir={tmp_path / 'sweep2'}",
        uri=uri,
        cwd=tmp_path,
    )
    assert len(client.search_runs([exp.experiment_id], points, max_results=100)) == len(runs) + 1
    (sweep,) = client.search_runs([exp.experiment_id], "tags.`lcbench.stage` = 'sweep'")
    assert sweep.data.metrics["sweep/skipped"] == len(METHODS)  # the same parent, again
