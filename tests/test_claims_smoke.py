"""End to end at toy scale: the calibration and claims sweeps (the published code's world with
its learner among them) into a temp store, then the report's claims matrix, one-at-a-time and
calibration tables, each checked against the runs' own episodes read back from MLflow."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

REPO = Path(__file__).resolve().parents[1]
WORLDS = ["default", "no_yield", "struck_stay", "original_code"]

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


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    root = tmp_path_factory.mktemp("claims")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    # the calibration sweep through make reproduce's command, before any result is archived
    proc = _run(
        [
            "pipelines.reproduce",
            "experiments=[smoke_calibration]",
            "jobs=2",
            "report=false",
            f'archive_overrides=["dir={root / "runs"}"]',
            f"timing_file={root / 'timing.json'}",
        ],
        uri,
    )
    assert f"import results: none yet ({root / 'runs'} is absent)" in proc.stdout
    _run(
        [
            "pipelines.train",
            "--multirun",
            "experiment=smoke_claims",
            "hydra.launcher.n_jobs=2",
            f"hydra.sweep.dir={root / 'smoke_claims'}",
        ],
        uri,
    )
    out = root / "report"
    _run(
        [
            "pipelines.report",
            f"out_dir={out}",
            "claims_experiments=[smoke_claims]",
            f"claims_worlds=[{','.join(WORLDS)}]",
            "one_at_a_time_worlds=[default,no_yield,struck_stay]",
            "calibration_experiment=smoke_calibration",
            "bootstrap.n_resamples=500",
            "gif.enabled=false",
        ],
        uri,
    )
    client = MlflowClient(tracking_uri=uri)
    return client, client.get_experiment_by_name("lcbench").experiment_id, out


def test_reproduce_times_the_machine_before_and_after_each_sweep(smoke):
    _, _, out = smoke
    timing = json.loads((out.parent / "timing.json").read_text())
    assert "update round" in timing["probe"]["unit"]
    assert timing["probe"]["before_ms"] > 0
    assert timing["smoke_calibration"]["exit"] == 0
    assert timing["smoke_calibration"]["probe_after_ms"] > 0


def _test_means(client, exp_id, world, method, metric, experiment="smoke_claims"):
    """Per seed: the mean of a test run's per-episode metric, read from MLflow."""
    runs = client.search_runs(
        [exp_id],
        f"tags.`lcbench.world` = '{world}' and tags.`lcbench.method` = '{method}' and "
        f"tags.`lcbench.stage` = 'test' and tags.`lcbench.experiment` = '{experiment}'",
    )
    out = {}
    for run in runs:
        history = client.get_metric_history(run.info.run_id, f"test/{metric}")
        out[int(run.data.tags["lcbench.seed"])] = np.mean([m.value for m in history])
    return out


def _expected_verdict(differences: list[float], sign: int) -> str:
    """A claim of no margin over two seeds: the percentile bootstrap of the mean of two
    differences spans them (min to max), so the claim holds when both go its way (sign), is
    reversed when both go the other, and is not resolved otherwise."""
    if all(sign * d > 0 for d in differences):
        return "holds"
    if all(sign * d < 0 for d in differences):
        return "reversed"
    return "not resolved"


def _calibration_runs(client, exp_id) -> dict[tuple, dict[str, float]]:
    """Per (density, desired speeds, traffic sees ego, method) of the calibration sweep's test
    runs (one seed, one lap each): the lap's speed, lane changes and cars sensed, and its
    collisions per 100 km, read from MLflow."""
    runs = client.search_runs(
        [exp_id],
        "tags.`lcbench.stage` = 'test' and tags.`lcbench.experiment` = 'smoke_calibration'",
    )
    out = {}
    for run in runs:
        p = run.data.params

        def episodes(metric, run_id=run.info.run_id):
            return [m.value for m in client.get_metric_history(run_id, f"test/{metric}")]

        low, high = json.loads(p["env.traffic_speed_range"])
        key = (
            float(p["env.traffic_density"]),
            f"{low:g}–{high:g} m/s",
            p["env.traffic_sees_ego"],
            run.data.tags["lcbench.method"],
        )
        assert key not in out, key
        out[key] = {
            "avg_speed_mph": np.mean(episodes("avg_speed_mph")),
            "lane_changes": np.mean(episodes("lane_changes")),
            "sensed_vehicles": np.mean(episodes("sensed_vehicles")),
            "collisions_per_100km": sum(episodes("collisions"))
            / sum(episodes("distance_m"))
            * 100_000.0,
            "n_episodes": len(episodes("avg_speed_mph")),
        }
    return out


def test_the_claims_matrix_is_the_runs_paired_differences(smoke):
    client, exp_id, out = smoke
    matrix = {(r["world"], r["claim"]): r for r in _rows(out / "claims_matrix.csv")}
    assert {w for w, _ in matrix} == set(WORLDS) and len(matrix) == 5 * len(WORLDS)
    for world in WORLDS:
        for claim, metric, baseline, sign in (
            ("C3", "lane_changes", "dqn", -1),  # fewer lane changes
            ("C4", "avg_speed_mph", "rules_only", +1),  # faster
        ):
            a = _test_means(client, exp_id, world, "rule_dqn", metric)
            b = _test_means(client, exp_id, world, baseline, metric)
            assert sorted(a) == sorted(b) == [0, 1]
            differences = [a[s] - b[s] for s in (0, 1)]
            row = matrix[(world, claim)]
            assert float(row["difference"]) == pytest.approx(np.mean(differences)), (world, claim)
            assert float(row["low"]) == pytest.approx(min(differences)), (world, claim)
            assert float(row["high"]) == pytest.approx(max(differences)), (world, claim)
            assert int(row["n_seeds"]) == 2 and row["seeds"] == "0,1"
            assert row["verdict"] == _expected_verdict(differences, sign), (world, claim)


def test_the_code_world_runs_the_code_learner_and_world(smoke):
    client, exp_id, _ = smoke
    runs = client.search_runs(
        [exp_id], "tags.`lcbench.world` = 'original_code' and tags.`lcbench.stage` = 'train'"
    )
    assert len(runs) == 4  # dqn and rule_dqn, 2 seeds
    for run in runs:
        p = run.data.params
        assert p["agent.network"] == "keras_as_run" and p["agent.updates_per_decision"] == "16"
        assert (
            p["agent.epsilon.schedule"] == "staged" and p["env.ego_speed_rule"] == "original_code"
        )
        assert p["env.traffic_sees_ego"] == "False" and p["env.collision_shape"] == "box"
        assert p["env.reward"] == "original_code" and p["env.lap_length_m"] == "300.0"


def test_the_one_at_a_time_table_and_the_calibration(smoke):
    client, exp_id, out = smoke
    rows = {(r["world"], r["method"]): r for r in _rows(out / "one_at_a_time.csv")}
    assert set(rows) == {
        (w, m) for w in ("default", "no_yield", "struck_stay") for m in ("dqn", "rule_dqn")
    }
    assert float(rows["default", "dqn"]["avg_speed_mph_delta"]) == 0.0
    a = _test_means(client, exp_id, "no_yield", "dqn", "avg_speed_mph")
    b = _test_means(client, exp_id, "default", "dqn", "avg_speed_mph")
    assert float(rows["no_yield", "dqn"]["avg_speed_mph_delta"]) == pytest.approx(
        np.mean([a[s] - b[s] for s in (0, 1)])
    )
    calibration = _rows(out / "calibration.csv")
    assert len(calibration) == 2 * 2 * 2 * 2  # density x speeds x yields x two baselines
    runs = _calibration_runs(client, exp_id)
    assert sorted(runs) == sorted(
        (density, speeds, sees, method)
        for density in (5.0, 20.0)
        for speeds in ("13–21 m/s", "18–24 m/s")
        for sees in ("True", "False")
        for method in ("keep_lane", "rules_only")
    )
    for row in calibration:
        key = (float(row["density"]), row["speed_range"], row["sees_ego"], row["method"])
        expected = runs[key]
        for column, value in expected.items():
            assert float(row[column]) == pytest.approx(value), (key, column)
    assert len({row["sensed_vehicles"] for row in calibration}) > 1  # the traffic differs
    page = (out / "index.html").read_text()
    assert "Claims matrix" in page and "Calibration" in page
