"""The report stage on a small real MLflow SQLite store with known values.

The store is written through the real MlflowClient with the contract's tag and metric names;
every number the report prints is then checked against the value the fixture put in.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pandas as pd
import pytest
from conftest import REPO, free_port
from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

from lcbench.report import figures, tables
from lcbench.report.build import GifConfig, ReportConfig, build_report
from lcbench.report.data import RunData, current_semantics
from lcbench.report.tables import BootstrapConfig

SEEDS = (0, 1, 2)
N_TEST, N_TRAIN, EPISODE_M = 10, 12, 5000.0


def _log_run(client, exp_id, tags, metrics, status="FINISHED", start_time=None):
    """One run; `metrics` maps a key to per-episode values (step = episode index)."""
    run = client.create_run(exp_id, tags=tags, start_time=start_time)
    rid = run.info.run_id
    batch = [
        Metric(key, float(v), 1_000 + step, step)
        for key, values in metrics.items()
        for step, v in enumerate(values)
    ]
    for i in range(0, len(batch), 900):
        client.log_batch(rid, metrics=batch[i : i + 900])
    if status != "RUNNING":
        client.set_terminated(rid, status)
    return rid


def _tags(method, reward, rules, seed, stage, experiment, train_run_id=None, semantics=None):
    tags = {
        "lcbench.method": method,
        "lcbench.reward": reward,
        "lcbench.rules": rules,
        "lcbench.seed": str(seed),
        "lcbench.stage": stage,
        "lcbench.experiment": experiment,
        # one config per (method, reward, rules, seed, stage); reruns share it
        "lcbench.config_hash": f"{method}-{reward}-{rules}-{seed}-{stage}",
        "lcbench.semantics": semantics or current_semantics(method),
    }
    if train_run_id:
        tags["lcbench.train_run_id"] = train_run_id
    return tags


# Known per-seed test values, each episode different: the per-episode offsets sum to zero, so a
# seed's mean is its base value while its first (+3), last (-1), max (+4), min (-4) and median
# (-0.5) are not. dqn: speed 40+s, 30+s lane changes, 8-s collision episodes (the first one with
# two collisions) -> safety (2+s)/10, collisions/100 km = (9-s)/50 km*100. rule_dqn: speed 45+s,
# 8+s lane changes, 2-s collision episodes (one each) -> safety (8+s)/10. rules_only: 44, 5,
# safety 1. Distances 5000 m + 100 m x offset: 50 km per run.
OFFSETS = (3, -1, -2, 4, -4, 0, 1, -3, 3, -1)
KNOWN = {
    "dqn": {"speed": lambda s: 40 + s, "lanes": lambda s: 30 + s, "crash_eps": lambda s: 8 - s},
    "rule_dqn": {"speed": lambda s: 45 + s, "lanes": lambda s: 8 + s, "crash_eps": lambda s: 2 - s},
    "rules_only": {"speed": lambda s: 44, "lanes": lambda s: 5, "crash_eps": lambda s: 0},
}
RESUMED_LANE_CHANGES = 8.0  # rule_dqn seed 0's test episode 0, logged again after a resume


def _test_metrics(method, seed, chain=0.0):
    k = KNOWN[method]
    crashes = [1 if ep < k["crash_eps"](seed) else 0 for ep in range(N_TEST)]
    if method == "dqn":
        crashes[0] = 2
    return {
        "test/avg_speed_mph": [k["speed"](seed) + o for o in OFFSETS],
        "test/lane_changes": [k["lanes"](seed) + o for o in OFFSETS],
        "test/collisions": crashes,
        "test/chain_collisions": [chain * (1 + o / 10) for o in OFFSETS],
        "test/distance_m": [EPISODE_M + 100.0 * o for o in OFFSETS],
        "test/return": [10.0 + o for o in OFFSETS],
    }


def _train_metrics(method, seed):
    base = 60.0 if method == "dqn" else 50.0
    return {
        "train/lane_changes": [base - ep + seed for ep in range(N_TRAIN)],
        "train/avg_speed_mph": [30.0 + ep for ep in range(N_TRAIN)],
        "train/collisions": [1.0] * N_TRAIN,
        "train/return": [float(ep) for ep in range(N_TRAIN)],
        "train/epsilon": [0.99**ep for ep in range(N_TRAIN)],
        "train/decisions": [300.0] * N_TRAIN,
        "train/rule_vetoes": [0.0] * N_TRAIN,
        "train/chain_collisions": [0.0] * N_TRAIN,
        "train/distance_m": [EPISODE_M] * N_TRAIN,
    }


def _log_cost(client, rid, resumed):
    """perf/ metrics as a training run logs them: 300 s, 30,000 decisions, 60% updating; a
    resumed run logs two segments (100 s at 50% and 200 s at 80% updating)."""
    if resumed:
        segments = [(0, 100.0, 10_000, 0.5), (6, 200.0, 20_000, 0.8)]
    else:
        segments = [(0, 300.0, 30_000, 0.6)]
    for step, seconds, decisions, update in segments:
        values = {
            "perf/seconds": seconds,
            "perf/cpu_seconds": seconds,
            "perf/decisions": decisions,
            "perf/updates": decisions,
            "perf/share_update": update,
            "perf/share_simulation": 1 - update,
        }
        client.log_batch(rid, metrics=[Metric(k, v, 2_000 + step, step) for k, v in values.items()])


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("mlflow")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment("lcbench", artifact_location=(root / "art").as_uri())
    # Runs of older semantics versions, newer than all others, with absurd values: ignored.
    for stage in ("train", "test"):
        _log_run(
            client,
            exp_id,
            _tags("dqn", "paper", "off", 0, stage, "paper_table", semantics="env=1,learner=1"),
            {f"{stage}/avg_speed_mph": [1.0] * N_TEST, f"{stage}/lane_changes": [999.0] * N_TEST},
            start_time=10**13,
        )
    # An older duplicate of dqn seed 0 with absurd values: the newer run must win.
    _log_run(
        client,
        exp_id,
        _tags("dqn", "paper", "off", 0, "test", "paper_table"),
        {"test/avg_speed_mph": [1.0] * N_TEST},
        start_time=1,
    )
    for method, rules in (("dqn", "off"), ("rule_dqn", "on")):
        for s in SEEDS:
            tr = _log_run(
                client,
                exp_id,
                _tags(method, "paper", rules, s, "train", "paper_table"),
                _train_metrics(method, s),
            )
            _log_cost(client, tr, resumed=method == "rule_dqn" and s == 0)
            _log_run(
                client,
                exp_id,
                _tags(method, "paper", rules, s, "test", "paper_table", tr),
                _test_metrics(method, s),
            )
    for s in SEEDS:
        _log_run(
            client,
            exp_id,
            _tags("rules_only", "paper", "on", s, "test", "paper_table"),
            {
                **_test_metrics("rules_only", s),
                # Summaries as the test stage logs them: right for seeds 0 and 1, wrong for 2.
                "test/safety_rate": [1.0 if s < 2 else 0.5],
                "test/mean_lane_changes": [5.0],
            },
        )
    # Unfinished runs must not count.
    bad = {"test/avg_speed_mph": [99.0] * N_TEST, "test/lane_changes": [999.0] * N_TEST}
    _log_run(
        client,
        exp_id,
        _tags("rule_dqn", "paper", "on", 7, "test", "paper_table"),
        bad,
        status="RUNNING",
    )
    _log_run(
        client,
        exp_id,
        _tags("keep_lane", "paper", "off", 0, "test", "paper_table"),
        bad,
        status="FAILED",
    )
    # The test stage's clip, logged by rule_dqn seed 1 only: the report must find that one.
    clip_run = client.search_runs(
        [exp_id],
        "tags.`lcbench.method` = 'rule_dqn' and "
        "tags.`lcbench.stage` = 'test' and tags.`lcbench.seed` = '1'",
    )[0].info.run_id
    gif = root / "test_lap.gif"
    frames = [np.full((8, 12, 3), 40 * k, dtype=np.uint8) for k in range(4)]
    imageio.mimsave(gif, frames, duration=100, loop=0)
    client.log_artifact(clip_run, str(gif), "video")
    # A step logged twice (resume): the later value counts.
    rid = client.search_runs(
        [exp_id],
        "tags.`lcbench.method` = 'rule_dqn' and "
        "tags.`lcbench.stage` = 'test' and tags.`lcbench.seed` = '0' and "
        "attributes.status = 'FINISHED'",
    )[0].info.run_id
    client.log_batch(rid, metrics=[Metric("test/lane_changes", 500.0, 500, 0)])
    client.log_batch(rid, metrics=[Metric("test/lane_changes", RESUMED_LANE_CHANGES, 5_000, 0)])
    # Reward ablation: chain_collision with chain collisions 0.5 (on) / 2.0 (off) per episode.
    # Its `paper` variant is absent, as when the sweep skips configs paper_table FINISHED.
    for reward in ("chain_collision",):
        for method, rules, chain in (("rule_dqn", "on", 0.5), ("dqn", "off", 2.0)):
            for s in (0, 1):
                _log_run(
                    client,
                    exp_id,
                    _tags(method, reward, rules, s, "test", "reward_ablation"),
                    _test_metrics(method, s, chain=chain),
                )
    return uri


@pytest.fixture(scope="module")
def report(store, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    cfg = ReportConfig(
        tracking_uri=store,
        out_dir=str(out),
        progress=False,
        bootstrap=BootstrapConfig(n_resamples=2000, seed=0),
        gif=GifConfig(enabled=True),
    )
    return build_report(cfg)


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _by_hand(method, seed, chain=0.0):
    """One test run reduced by hand from the episodes the fixture logged: the mean over episodes
    of speed, lane changes and chain collisions, the share of episodes without a collision, and
    all collisions over all kilometres driven, per 100 km."""
    m = _test_metrics(method, seed, chain)
    lanes = list(m["test/lane_changes"])
    if (method, seed) == ("rule_dqn", 0):
        lanes[0] = RESUMED_LANE_CHANGES  # the later of the two values logged for that step
    coll, km = m["test/collisions"], sum(m["test/distance_m"]) / 1000.0
    return {
        "avg_speed_mph": sum(m["test/avg_speed_mph"]) / N_TEST,
        "lane_changes": sum(lanes) / N_TEST,
        "safety_rate": sum(1 for c in coll if c == 0) / N_TEST,
        "collisions_per_100km": sum(coll) / km * 100.0,
        "chain_collisions": sum(m["test/chain_collisions"]) / N_TEST,
    }


def _hand_bootstrap(values, n_resamples, seed, confidence=0.95):
    """Percentile bootstrap of the mean: resample the values with replacement n_resamples times
    from numpy's default_rng(seed), take each resample's mean, then the alpha/2 and 1 - alpha/2
    quantiles of those means."""
    values = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    means = [
        values[rng.integers(0, len(values), size=len(values))].mean() for _ in range(n_resamples)
    ]
    alpha = 1.0 - confidence
    low, high = np.quantile(means, [alpha / 2, 1 - alpha / 2])
    return low, high


def test_every_file_is_written(report):
    for rel in (
        "paper_table.md",
        "paper_table.csv",
        "paper_table.tex",
        "ablation_table.md",
        "ablation_table.csv",
        "compute.md",
        "index.html",
        "figures/lane_changes_train_test.png",
        "figures/training_curves.png",
        "figures/reward_ablation.png",
        "figures/test_lap.gif",
    ):
        path = report.out_dir / rel
        assert path.exists() and path.stat().st_size > 0, rel


def test_fixture_episodes_differ_so_a_reduction_other_than_the_mean_shows():
    speed = _test_metrics("dqn", 1)["test/avg_speed_mph"]
    mean = sum(speed) / len(speed)
    assert mean == 41.0
    others = (max(speed), min(speed), speed[0], speed[-1], float(np.median(speed)))
    assert all(other != mean for other in others)


def test_per_seed_numbers_are_the_episodes_reduced_by_hand(report):
    rows = _rows(report.out_dir / "paper_table_per_seed.csv")
    got = {(r["method"], int(r["seed"])): r for r in rows}
    assert sorted(got) == [(m, s) for m in ("dqn", "rule_dqn", "rules_only") for s in SEEDS]
    for (method, seed), row in got.items():
        assert int(row["n_episodes"]) == N_TEST
        for key, want in _by_hand(method, seed).items():
            assert float(row[key]) == pytest.approx(want, rel=1e-9), (method, seed, key)
    # a few of them written out: dqn seed 0 has 8 crash episodes, 9 collisions, 50 km
    assert _by_hand("dqn", 0)["safety_rate"] == 0.2
    assert _by_hand("dqn", 0)["collisions_per_100km"] == pytest.approx(18.0)
    assert _by_hand("rule_dqn", 0)["lane_changes"] == pytest.approx(7.7)


def test_paper_intervals_are_a_percentile_bootstrap_over_seeds(report):
    rows = {r["method"]: r for r in _rows(report.out_dir / "paper_table.csv")}
    for method in ("dqn", "rule_dqn"):
        for key in ("avg_speed_mph", "lane_changes", "safety_rate", "collisions_per_100km"):
            per_seed = [_by_hand(method, s)[key] for s in SEEDS]
            low, high = _hand_bootstrap(per_seed, n_resamples=2000, seed=0)
            row = rows[method]
            assert float(row[key]) == pytest.approx(np.mean(per_seed), rel=1e-9), (method, key)
            assert float(row[f"{key}_lo"]) == pytest.approx(low, rel=1e-9), (method, key)
            assert float(row[f"{key}_hi"]) == pytest.approx(high, rel=1e-9), (method, key)
    # dqn speed over seeds 40, 41, 42: a real interval, not the degenerate one
    assert float(rows["dqn"]["avg_speed_mph_lo"]) < 41.0 < float(rows["dqn"]["avg_speed_mph_hi"])


def test_paper_table_numbers_match_the_store(report):
    rows = {r["method"]: r for r in _rows(report.out_dir / "paper_table.csv")}
    assert list(rows) == ["dqn", "rule_dqn", "rules_only", "keep_lane", "mobil"]
    for col in (
        "avg_speed_mph",
        "avg_speed_mph_lo",
        "avg_speed_mph_hi",
        "paper_avg_speed_mph",
        "lane_changes",
        "safety_rate",
        "collisions_per_100km",
        "n_seeds",
    ):
        assert col in rows["dqn"]
    dqn, rule = rows["dqn"], rows["rule_dqn"]
    assert int(dqn["n_seeds"]) == 3 and int(rule["n_seeds"]) == 3
    assert float(dqn["avg_speed_mph"]) == pytest.approx(41.0)
    assert float(dqn["lane_changes"]) == pytest.approx(31.0)
    assert float(dqn["safety_rate"]) == pytest.approx(0.3)
    assert float(dqn["collisions_per_100km"]) == pytest.approx(16.0)  # seeds 18, 16, 14
    assert float(rule["avg_speed_mph"]) == pytest.approx(46.0)
    assert float(rule["lane_changes"]) == pytest.approx(8.9)  # the resumed step's later value
    assert float(rule["safety_rate"]) == pytest.approx(0.9)
    assert float(rule["collisions_per_100km"]) == pytest.approx(2.0)
    assert float(dqn["paper_avg_speed_mph"]) == 46 and float(rule["paper_lane_changes"]) == 8.8
    ro = rows["rules_only"]
    assert float(ro["safety_rate"]) == 1.0 and float(ro["safety_rate_lo"]) == 1.0
    assert int(rows["keep_lane"]["n_seeds"]) == 0 and rows["keep_lane"]["avg_speed_mph"] == ""
    assert "paper_collisions_per_100km" not in rows["dqn"]


# docs/paper.md, "Results to regenerate": the report's table (10 test episodes after 100
# training episodes, one seed) and its figure "Frequency of lane changes" (training mean 64.1).
PAPER = {
    "dqn": {"avg_speed_mph": "46", "lane_changes": "36.20", "safety_rate": "0.2"},
    "rule_dqn": {"avg_speed_mph": "47", "lane_changes": "8.80", "safety_rate": "0.8"},
}
PAPER_TRAIN_LANE_CHANGES, PAPER_TEST_LANE_CHANGES = 64.1, 10


def test_every_paper_value_is_the_reports_own(report):
    """Each of the paper's six numbers beside the method it belongs to, in the CSV (as numbers)
    and in the Markdown table (as the paper prints them); no other method has one."""
    assert tables.PAPER_VALUES == {
        method: {key: float(text) for key, text in values.items()}
        for method, values in PAPER.items()
    }
    assert tables.PAPER_TEXT == PAPER
    assert (figures.REPORT_TRAIN_MEAN, figures.REPORT_TEST_MEAN) == (64.1, 10.0)
    rows = {r["method"]: r for r in _rows(report.out_dir / "paper_table.csv")}
    for method in rows:
        for key in ("avg_speed_mph", "lane_changes", "safety_rate"):
            got = rows[method][f"paper_{key}"]
            if method in PAPER:
                assert float(got) == float(PAPER[method][key]), (method, key)
            else:
                assert got == "", (method, key)
    md = (report.out_dir / "paper_table.md").read_text().split("\n\n")
    (table,) = [t for t in md if t.startswith("| Method |") and "| Paper |" in t]  # the first
    lines = table.splitlines()
    paper_cols = [i for i, h in enumerate(lines[0].split(" | ")) if h == "Paper"]
    assert len(paper_cols) == 3
    for method, label in (("dqn", "DQN"), ("rule_dqn", "Rule-based DQN")):
        (line,) = [line for line in lines if line.startswith(f"| {label} | ")]
        cells = line.split(" | ")
        expected = [PAPER[method][k] for k in ("avg_speed_mph", "lane_changes", "safety_rate")]
        assert [cells[i] for i in paper_cols] == expected, method


def test_the_lane_change_sentence_beside_the_figure(report):
    """The first 10 of the 12 training episodes (60 - ep + seed for DQN, 50 - ep + seed for
    rule-based DQN: 56.5 and 46.5 over seeds 0, 1, 2; all 12 would give 55.5 and 45.5) and the
    test episodes (31.0; 8.9 with seed 0's resumed step), next to the report's 64.1 / ~10."""
    page = (report.out_dir / "index.html").read_text()
    assert (
        "Mean lane changes per episode, first (up to) 10 training episodes / test episodes, "
        "over seeds: DQN 56.5 / 31.0; Rule-based DQN 46.5 / 8.9; Rules only n/a / 5.0 "
        f"(the report: {PAPER_TRAIN_LANE_CHANGES} / about {PAPER_TEST_LANE_CHANGES}, "
        "rule-based DQN, one seed)."
    ) in page


def _run_data(runs: list[tuple[str, str, str, str, str, list[float]]]) -> RunData:
    """Runs (run_id, stage, method, experiment, reward, lane changes per episode), the
    episodes logged in reverse step order."""
    run_rows, episodes = [], []
    for run_id, stage, method, experiment, reward, values in runs:
        run_rows.append(
            {
                "run_id": run_id,
                "stage": stage,
                "method": method,
                "experiment": experiment,
                "reward": reward,
            }
        )
        for step in reversed(range(len(values))):
            episodes.append({"run_id": run_id, "step": step, "lane_changes": values[step]})
    return RunData(pd.DataFrame(run_rows), pd.DataFrame(episodes), "sqlite:///unused.db")


def test_lane_change_means_of_a_constructed_store():
    """Per method: the mean over seeds of its first 10 training episodes (by step) and of all
    its test episodes; another experiment's or reward's runs do not count."""
    data = _run_data(
        [
            # first 10: 0..9 (4.5) and 20..38 by twos (29): 16.75 over both; the 11th and 12th
            # episodes (1000) do not count
            ("a", "train", "rule_dqn", "paper_table", "paper", [*range(10), 1000.0, 1000.0]),
            ("b", "train", "rule_dqn", "paper_table", "paper", [*range(20, 40, 2), 1000.0]),
            ("c", "test", "rule_dqn", "paper_table", "paper", [4.0, 6.0, 11.0]),  # 7
            ("d", "test", "rule_dqn", "paper_table", "paper", [3.0, 6.0, 6.0]),  # 5: 6.0 both
            ("e", "test", "mobil", "paper_table", "paper", [2.0, 3.0]),
            ("f", "train", "dqn", "paper_table", "paper", [70.0] * 4 + [10.0] * 4),  # 40.0
            ("g", "train", "rule_dqn", "other", "paper", [500.0] * 10),
            ("h", "test", "rule_dqn", "paper_table", "chain_collision", [500.0] * 10),
            ("i", "test", "keep_lane", "other", "paper", [500.0]),
        ]
    )
    sentence = figures.lane_change_means(data, experiment="paper_table")
    assert sentence == (
        "Mean lane changes per episode, first (up to) 10 training episodes / test episodes, "
        "over seeds: DQN 40.0 / n/a; Rule-based DQN 16.8 / 6.0; MOBIL n/a / 2.5 "
        "(the report: 64.1 / about 10, rule-based DQN, one seed)."
    )
    three = figures.lane_change_means(data, experiment="paper_table", n_train=3, methods=["dqn"])
    assert "over seeds: DQN 70.0 / n/a (" in three
    other = figures.lane_change_means(data, experiment="other", methods=["rule_dqn", "keep_lane"])
    assert "Rule-based DQN 500.0 / n/a; Keep lane n/a / 500.0 (" in other
    assert figures.lane_change_means(data, experiment="none") == "No lane-change data to average."


def test_paper_markdown_and_latex(report):
    md = (report.out_dir / "paper_table.md").read_text()
    assert "| Keep lane | 0 | no runs |" in md
    assert "| DQN | 3 | 41.0 [" in md and "| 46 |" in md and "36.20" in md
    assert "Does rule-based DQN beat DQN? Yes" in md
    # Safety difference is +0.6 on every seed: a zero-width paired interval.
    assert "Safety rate +0.60 [+0.60, +0.60]" in md and "paired by seed, n=3" in md
    tex = (report.out_dir / "paper_table.tex").read_text()
    assert r"\begin{tabular}" in tex and r"Rule-based DQN & 3 & 46.0" in tex
    assert tex.count(r"\\") == 5 + 1


def test_iqm_columns_and_their_stratified_intervals(report):
    """With 3 seeds the IQM trims nothing (a quarter of 3 is under one seed): it is the mean of
    the per-seed numbers; its interval over seeds lies within them, its interval over episodes
    moves only where a seed's test episodes differ."""
    rows = {r["method"]: r for r in _rows(report.out_dir / "paper_table.csv")}
    for method in ("dqn", "rule_dqn"):
        for key in ("avg_speed_mph", "lane_changes", "safety_rate", "collisions_per_100km"):
            per_seed = [_by_hand(method, s)[key] for s in SEEDS]
            row = rows[method]
            assert float(row[f"{key}_iqm"]) == pytest.approx(np.mean(per_seed)), (method, key)
            low, high = float(row[f"{key}_iqm_lo"]), float(row[f"{key}_iqm_hi"])
            iqm = float(row[f"{key}_iqm"])
            assert min(per_seed) - 1e-12 <= low <= iqm <= high <= max(per_seed) + 1e-12
            assert float(row[f"{key}_iqm_ep_lo"]) <= iqm <= float(row[f"{key}_iqm_ep_hi"])
    dqn, ro = rows["dqn"], rows["rules_only"]
    assert float(dqn["avg_speed_mph_iqm_lo"]) < 41.0 < float(dqn["avg_speed_mph_iqm_hi"])
    assert float(dqn["avg_speed_mph_iqm_ep_lo"]) < 41.0 < float(dqn["avg_speed_mph_iqm_ep_hi"])
    # rules only never crashes: no resample of its episodes or seeds can move its safety
    assert float(ro["safety_rate_iqm_ep_lo"]) == float(ro["safety_rate_iqm_ep_hi"]) == 1.0
    assert rows["keep_lane"]["avg_speed_mph_iqm"] == ""  # no runs


def test_probability_of_improvement_per_metric(report):
    """Rule-based DQN is faster, changes lanes less, is safer and collides less than DQN on
    every pair of seeds of the fixture: 1.0 on each metric, and no resample changes that."""
    poi = {r["metric"]: r for r in _rows(report.out_dir / "paper_improvement.csv")}
    assert list(poi) == ["avg_speed_mph", "lane_changes", "safety_rate", "collisions_per_100km"]
    assert [poi[k]["better"] for k in poi] == ["higher", "lower", "higher", "lower"]
    for r in poi.values():
        assert float(r["poi"]) == float(r["poi_lo"]) == float(r["poi_hi"]) == 1.0
        assert int(r["n"]) == int(r["n_baseline"]) == 3
    md = (report.out_dir / "paper_table.md").read_text()
    assert "## IQM and probability of improvement" in md
    assert "| P(Rule-based DQN better than DQN) | 3 vs 3 | 1.00 [1.00, 1.00] |" in md
    assert "| DQN | 3 | 41.0 [" in md.split("## IQM")[1]  # the IQM line of DQN
    page = (report.out_dir / "index.html").read_text()
    assert "interquartile mean" in page and "P(Rule-based DQN better than DQN)" in page


def test_comparison_intervals(report):
    d = report.comparison.diffs
    assert report.comparison.paired and report.comparison.n == 3
    assert d["avg_speed_mph"].estimate == pytest.approx(5.0) and d["avg_speed_mph"].width == 0
    assert d["lane_changes"].estimate == pytest.approx(-22.1)  # -22.3, -22, -22
    assert d["safety_rate"].excludes_zero()


def test_ablation_table(report):
    rows = _rows(report.out_dir / "ablation_table.csv")
    assert len(rows) == 12  # 6 reward variants x filter on/off, missing ones kept
    by = {(r["reward"], r["rules"]): r for r in rows}
    on, off = by[("chain_collision", "on")], by[("chain_collision", "off")]
    assert on["method"] == "rule_dqn" and int(on["n_seeds"]) == 2
    assert float(on["chain_collisions"]) == pytest.approx(0.5)
    assert float(off["chain_collisions"]) == pytest.approx(2.0)
    assert float(off["safety_rate"]) == pytest.approx(0.25)
    assert int(by[("speed_only", "on")]["n_seeds"]) == 0
    assert on["source"] == "reward_ablation"
    # Filled from paper_table, restricted to the ablation's seeds 0 and 1.
    paper_on = by[("paper", "on")]
    assert paper_on["source"] == "paper_table" and paper_on["seeds"] == "0,1"
    assert float(paper_on["safety_rate"]) == pytest.approx(0.85)
    assert float(paper_on["chain_collisions"]) == 0.0
    md = (report.out_dir / "ablation_table.md").read_text()
    assert md.count("no runs") == 8 * 5 and "Chain collisions / episode" in md


def test_compute_table_sums_what_the_runs_logged(report):
    table = report.compute.set_index(["experiment", "stage"])
    train = table.loc[("paper_table", "train")]
    assert train["runs"] == 6 and train["timed_runs"] == 6
    assert train["total_min"] == pytest.approx(30.0) and train["per_run_min"] == pytest.approx(5.0)
    assert train["decisions_per_run"] == pytest.approx(30_000)
    assert train["decisions_per_s"] == pytest.approx(100.0)
    # 5 runs x 300 s at 60% and the resumed run's 100 s at 50% + 200 s at 80%, over 1800 s.
    assert train["share_update"] == pytest.approx(1110 / 1800)
    assert train["share_update"] + train["share_simulation"] == pytest.approx(1.0)
    assert pd.isna(train["share_plumbing"])
    test = table.loc[("paper_table", "test")]
    assert test["runs"] == 9 and test["timed_runs"] == 9 and pd.isna(test["decisions_per_s"])
    assert table.loc[("reward_ablation", "test")]["runs"] == 4
    assert ("reward_ablation", "train") not in table.index
    md = (report.out_dir / "compute.md").read_text()
    assert "| paper_table | train | 6 | 30.0 | 5.00 | 30.0 | 30,000 | 100 | 61.7 | 38.3 | — |" in md
    assert "Compute" in (report.out_dir / "index.html").read_text()


def test_html_is_self_contained(report):
    page = (report.out_dir / "index.html").read_text()
    assert page.count("data:image/png;base64,") == 8  # precision and transfer the last two
    assert "data:image/gif;base64," in page
    assert "<script" not in page and "<link" not in page and 'src="http' not in page
    assert "Does rule-based DQN beat DQN?" in page
    # The clip is the GIF rule_dqn seed 1's test run logged, byte for byte.
    assert "Rule-based DQN, seed 1" in report.gif_note and "Rule-based DQN, seed 1" in page
    logged = Path(report.data.tracking_uri.removeprefix("sqlite:///")).parent / "test_lap.gif"
    assert (report.out_dir / "figures" / "test_lap.gif").read_bytes() == logged.read_bytes()
    assert "older duplicate run" in page
    assert "2 run(s) computed under other semantics versions" in page
    # Train lane changes 60-ep+s (dqn), 50-ep+s (rule_dqn) over episodes 0..9, seeds 0..2.
    assert "DQN 56.5 / 31.0; Rule-based DQN 46.5 / 8.9; Rules only n/a / 5.0" in page
    assert page.count("summaries disagree") == 1 and "test/safety_rate=0.5 vs 1" in page


def test_report_run_logged_to_mlflow(report, store):
    client = MlflowClient(tracking_uri=store)
    run = client.get_run(report.report_run_id)
    assert run.info.status == "FINISHED" and run.data.tags["lcbench.stage"] == "report"
    top = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"index.html", "paper_table.md", "paper_table.csv", "ablation_table.md"} <= top
    figs = {a.path for a in client.list_artifacts(run.info.run_id, "figures")}
    assert "figures/training_curves.png" in figs and "figures/test_lap.gif" in figs


def test_empty_store_reports_missing_data(tmp_path):
    uri = f"sqlite:///{tmp_path / 'empty.db'}"
    MlflowClient(tracking_uri=uri).search_experiments()  # creates the (empty) store
    cfg = ReportConfig(
        tracking_uri=uri,
        out_dir=str(tmp_path / "out"),
        progress=False,
        log_to_mlflow=False,
        gif=GifConfig(enabled=False),
    )
    res = build_report(cfg)
    md = (res.out_dir / "paper_table.md").read_text()
    table, iqm = md.split("## IQM")
    assert "not computed" in table and table.count("no runs") == 5 * 4
    assert iqm.count("no runs") == 5 * 4 + 4  # every method and the probability of improvement
    page = (res.out_dir / "index.html").read_text()
    assert "No FINISHED 'reward_ablation' test runs" in page
    assert not (res.out_dir / "figures" / "test_lap.gif").exists()


def _cli(*args, env_extra=None):
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", **(env_extra or {})}
    return subprocess.run(
        [sys.executable, "-m", "pipelines.report", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_cli_reads_tracking_uri_from_environment(store, tmp_path):
    out = tmp_path / "cli"
    proc = _cli(
        f"out_dir={out}",
        "gif.enabled=false",
        "log_to_mlflow=false",
        "bootstrap.n_resamples=500",
        env_extra={"MLFLOW_TRACKING_URI": store},
    )
    assert proc.returncode == 0, proc.stderr
    assert "Does rule-based DQN beat DQN? Yes" in proc.stdout
    assert (out / "index.html").exists()


def _one_error_line(proc) -> str:
    """Bad input, as the README promises it: exit status 2 and one line on stderr."""
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("lcbench-report: error: "), lines[0]
    return lines[0]


def test_cli_rejects_a_misspelt_key(tmp_path):
    """Refused before the report reads anything: the schema's own message, and no output."""
    line = _one_error_line(_cli(f"out_dir={tmp_path / 'out'}", "bootstrp.seed=1"))
    assert "Key 'bootstrp' not in 'ReportConfig'" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_report_against_a_tracking_server(mlflow_server, tmp_path):
    client = MlflowClient(tracking_uri=mlflow_server.url)
    exp_id = client.create_experiment("lcbench")
    for method, rules in (("dqn", "off"), ("rule_dqn", "on")):
        for s in (0, 1):
            tr = _log_run(
                client,
                exp_id,
                _tags(method, "paper", rules, s, "train", "paper_table"),
                _train_metrics(method, s),
            )
            _log_cost(client, tr, resumed=method == "rule_dqn" and s == 0)
            _log_run(
                client,
                exp_id,
                _tags(method, "paper", rules, s, "test", "paper_table", tr),
                _test_metrics(method, s),
            )
    cfg = ReportConfig(
        tracking_uri=mlflow_server.url,
        out_dir=str(tmp_path / "out"),
        progress=False,
        bootstrap=BootstrapConfig(n_resamples=500),
        gif=GifConfig(enabled=False),
    )
    res = build_report(cfg)
    rows = {r["method"]: r for r in _rows(res.out_dir / "paper_table.csv")}
    assert float(rows["dqn"]["avg_speed_mph"]) == pytest.approx(40.5)
    assert float(rows["rule_dqn"]["safety_rate"]) == pytest.approx(0.85)
    # The report run's artifacts went through the server's artifact proxy.
    top = {a.path for a in client.list_artifacts(res.report_run_id)}
    assert "index.html" in top
    assert any(mlflow_server.artifacts.rglob("index.html"))


def test_cli_fails_in_one_line_without_a_store(tmp_path):
    proc = _cli(f"out_dir={tmp_path / 'out'}", f"tracking_uri=sqlite:///{tmp_path / 'none.db'}")
    line = _one_error_line(proc)
    assert f"no MLflow store at {tmp_path / 'none.db'}" in line
    assert not (tmp_path / "none.db").exists()  # looked for, not created


def test_cli_fails_in_one_line_for_an_unreachable_server(tmp_path):
    port = free_port()
    proc = _cli(f"out_dir={tmp_path / 'out'}", f"tracking_uri=http://127.0.0.1:{port}")
    line = _one_error_line(proc)
    assert f"tracking server http://127.0.0.1:{port} is not reachable" in line


def test_report_is_deterministic(store, report, tmp_path):
    """Same store, same config: byte-identical tables (seeded bootstrap, report runs ignored)."""
    cfg = ReportConfig(
        tracking_uri=store,
        out_dir=str(tmp_path),
        progress=False,
        log_to_mlflow=False,
        bootstrap=BootstrapConfig(n_resamples=2000, seed=0),
        gif=GifConfig(enabled=False),
    )
    again = build_report(cfg)
    for rel in (
        "paper_table.csv",
        "paper_table.md",
        "paper_table.tex",
        "paper_improvement.csv",
        "ablation_table.csv",
    ):
        assert (again.out_dir / rel).read_bytes() == (report.out_dir / rel).read_bytes(), rel
