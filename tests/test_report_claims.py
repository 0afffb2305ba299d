"""The claims matrix, the one-at-a-time table and the calibration table, from a real MLflow
store whose runs have known per-seed values, against verdicts and differences worked out here."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

from lcbench.report import claims
from lcbench.report.build import GifConfig, ReportConfig, build_report
from lcbench.report.data import RunData, current_semantics, load_runs
from lcbench.report.tables import BootstrapConfig

SEEDS = (0, 1, 2, 3)
N = 10
OFFSETS = np.array([2, -1, 0, 3, -3, 1, -2, 0, -1, 1])  # sum 0: a seed's mean is its base value
BOOT = BootstrapConfig(n_resamples=2000, seed=0)
EXPERIMENTS = ["paper_table", "claims", "one_at_a_time"]


def log(client, exp, *, world, experiment, method, seed, stage, metrics, params=None, hash_=None):
    tags = {
        "lcbench.method": method,
        "lcbench.reward": "paper",
        "lcbench.rules": "on" if method != "dqn" else "off",
        "lcbench.seed": str(seed),
        "lcbench.stage": stage,
        "lcbench.experiment": experiment,
        "lcbench.world": world,
        "lcbench.config_hash": hash_ or f"{world}-{method}-{seed}-{stage}",
        "lcbench.semantics": current_semantics(method),
    }
    rid = client.create_run(exp, tags=tags).info.run_id
    batch = [
        Metric(f"{stage}/{k}", float(v), 1000 + i, i)
        for k, vs in metrics.items()
        for i, v in enumerate(vs)
    ]
    params = [Param(k, str(v)) for k, v in (params or {}).items()]
    client.log_batch(rid, metrics=batch, params=params)
    client.set_terminated(rid, "FINISHED")
    return rid


def episodes(speed, lanes, crash_episodes, sensed=12.0):
    collisions = [1.0 if i < crash_episodes else 0.0 for i in range(N)]
    return {
        "avg_speed_mph": speed + 0.1 * OFFSETS,
        "lane_changes": lanes + OFFSETS,
        "collisions": collisions,
        "chain_collisions": [0.0] * N,
        "distance_m": [5000.0] * N,
        "sensed_vehicles": sensed + 0.5 * OFFSETS,
    }


# Per (world, method): seed -> (speed, lane changes, crash episodes of 10).
VALUES = {
    ("default", "dqn"): lambda s: (40.0 + s, 30.0, 2 + s),
    ("default", "rule_dqn"): lambda s: (40.0 + s, 10.0 + s, 0),
    ("default", "rules_only"): lambda s: (42.0 + s, 5.0, 0),
    ("hostile", "dqn"): lambda s: (44.0, 30.0, 0),
    ("hostile", "rule_dqn"): lambda s: (41.0, 40.0, (0, 2, 0, 4)[s]),
}
EARLY_TRAIN_LANES = 50.0


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("claims")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("lcbench", artifact_location=(root / "art").as_uri())
    for (world, method), value in VALUES.items():
        experiment = "paper_table" if world == "default" else "claims"
        for s in SEEDS:
            speed, lanes, crashes = value(s)
            log(
                client,
                exp,
                world=world,
                experiment=experiment,
                method=method,
                seed=s,
                stage="test",
                metrics=episodes(speed, lanes, crashes),
            )
            if (world, method) == ("default", "rule_dqn"):
                train = {"lane_changes": [EARLY_TRAIN_LANES + o for o in OFFSETS] + [0.0] * 90}
                log(
                    client,
                    exp,
                    world=world,
                    experiment=experiment,
                    method=method,
                    seed=s,
                    stage="train",
                    metrics=train,
                )
    # The reward ablation's default-world runs are not a world's: absurd values, never counted.
    log(
        client,
        exp,
        world="default",
        experiment="reward_ablation",
        method="rule_dqn",
        seed=0,
        stage="test",
        metrics=episodes(1.0, 999.0, 10),
        hash_="ablation",
    )
    # Calibration: two traffic settings x two baselines, known speeds and cars in the grid.
    for density, sees, speed, sensed in ((5.0, True, 48.0, 6.0), (20.0, False, 30.0, 20.0)):
        for method, extra in (("keep_lane", 0.0), ("rules_only", 2.0)):
            log(
                client,
                exp,
                world="default",
                experiment="calibration",
                method=method,
                seed=0,
                stage="test",
                metrics=episodes(speed + extra, 0.0 if method == "keep_lane" else 9.0, 0, sensed),
                params={
                    "env.traffic_density": density,
                    "env.traffic_speed_range": "[13.0, 21.0]",
                    "env.traffic_sees_ego": sees,
                },
                hash_=f"cal-{density}-{method}",
            )
    return uri


@pytest.fixture(scope="module")
def data(store):
    return load_runs(store, progress=False)


def row(matrix, world, claim):
    return matrix[(matrix["world"] == world) & (matrix["claim"] == claim)].iloc[0]


def test_the_claims_matrix_verdicts_and_differences(data):
    matrix = claims.claims_matrix(data, ["default", "hostile", "absent"], EXPERIMENTS, BOOT)
    by_hand = {  # paired differences per seed, from VALUES
        ("default", "C1"): [1.0 - (8 - s) / 10 for s in SEEDS],
        ("default", "C2"): [0.0 for s in SEEDS],
        ("default", "C3"): [(10.0 + s) - 30.0 for s in SEEDS],
        ("default", "C4"): [-2.0 for s in SEEDS],
        ("default", "C5"): [(10.0 + s) - EARLY_TRAIN_LANES for s in SEEDS],
        ("hostile", "C1"): [0.0, -0.2, 0.0, -0.4],
        ("hostile", "C2"): [-3.0] * 4,
        ("hostile", "C3"): [10.0] * 4,
    }
    for (world, claim), diffs in by_hand.items():
        r = row(matrix, world, claim)
        assert r["difference"] == pytest.approx(np.mean(diffs)), (world, claim)
        assert r["n_seeds"] == 4 and r["low"] <= r["difference"] <= r["high"]
    verdicts = {
        (w, c): row(matrix, w, c)["verdict"]
        for w in ("default", "hostile", "absent")
        for c in ("C1", "C2", "C3", "C4", "C5")
    }
    assert [verdicts["default", c] for c in ("C1", "C2", "C3", "C4", "C5")] == [
        "holds",
        "holds",
        "holds",
        "reversed",
        "holds",
    ]
    assert [verdicts["hostile", c] for c in ("C1", "C2", "C3", "C4", "C5")] == [
        "not resolved",
        "reversed",
        "reversed",
        "no runs",
        "no runs",
    ]
    assert {verdicts["absent", c] for c in ("C1", "C2", "C3", "C4", "C5")} == {"no runs"}


def test_the_claims_matrix_probability_of_improvement(data):
    """P(a seed of the claim's side does better than a seed of the other, in the claim's
    direction), counted over every pair of the 4 x 4 seeds of VALUES, ties half."""
    matrix = claims.claims_matrix(data, ["default", "hostile", "absent"], EXPERIMENTS, BOOT)
    by_hand = {
        ("default", "C1"): 1.0,  # safety 1.0 against 0.8 .. 0.5
        ("default", "C2"): (6 + 4 / 2) / 16,  # speeds 40 + s on both sides: 6 wins, 4 ties
        ("default", "C3"): 1.0,  # 10 + s lane changes against 30, fewer is better
        ("default", "C4"): (1 + 2 / 2) / 16,  # 40 + i > 42 + j once, equal twice
        ("default", "C5"): 1.0,
        ("hostile", "C1"): (0.5 + 0 + 0.5 + 0) / 4,  # safety 1, .8, 1, .6 against 1.0
        ("hostile", "C2"): 0.0,
        ("hostile", "C3"): 0.0,
    }
    for (world, claim), expected in by_hand.items():
        r = row(matrix, world, claim)
        assert r["poi"] == pytest.approx(expected), (world, claim)
        assert 0.0 <= r["poi_low"] <= r["poi"] <= r["poi_high"] <= 1.0, (world, claim)
    c2 = row(matrix, "default", "C2")
    assert c2["poi_low"] < 0.5 < c2["poi_high"]  # a real interval from resampled seeds
    assert np.isnan(row(matrix, "absent", "C1")["poi"])
    header, rows = claims.claims_display(matrix, ["default", "hostile"])
    assert header[1:3] == ["C1: Rule-based DQN is safer than DQN", "C1: P(improvement)"]
    assert rows[0][2] == "1.00 [1.00, 1.00]" and rows[1][2].startswith("0.25 [")
    assert rows[1][-1] == "no runs"  # hostile C5: no early training


@pytest.mark.parametrize(
    "sign, low, high, margin, expected",
    [
        (+1, 0.1, 0.3, 0.0, "holds"),
        (+1, -0.3, -0.1, 0.0, "reversed"),
        (+1, -0.1, 0.3, 0.0, "not resolved"),
        (-1, -0.3, -0.1, 0.0, "holds"),
        (-1, 0.1, 0.3, 0.0, "reversed"),
        (+1, -0.4, 0.2, 0.5, "holds"),  # within the non-inferiority margin
        (+1, -0.7, -0.6, 0.5, "reversed"),
        (+1, -0.7, -0.2, 0.5, "not resolved"),
    ],
)
def test_verdict_rules(sign, low, high, margin, expected):
    claim = claims.Claim("X", "x", "m", "a", "b", sign, margin)
    iv = claims.Interval((low + high) / 2, low, high, 5)
    assert claims.verdict(iv, claim) == expected
    assert claims.verdict(claims.Interval(0.2, 0.2, 0.2, 1), claim) == "not resolved"


def test_the_one_at_a_time_table_differences_to_the_default_world(data):
    table = claims.world_table(data, ["default", "hostile"], EXPERIMENTS, BOOT)
    r = table[(table["world"] == "hostile") & (table["method"] == "rule_dqn")].iloc[0]
    assert r["avg_speed_mph_delta"] == pytest.approx(np.mean([41.0 - (40.0 + s) for s in SEEDS]))
    assert r["lane_changes_delta"] == pytest.approx(np.mean([40.0 - (10.0 + s) for s in SEEDS]))
    assert r["safety_rate"] == pytest.approx(np.mean([1.0, 0.8, 1.0, 0.6]))
    d = table[(table["world"] == "default") & (table["method"] == "rule_dqn")].iloc[0]
    assert d["avg_speed_mph_delta"] == 0.0 and d["n_seeds"] == 4
    header, rows = claims.world_display(table)
    assert "Δ" in rows[-1][3]


def test_the_calibration_table(data):
    table = claims.calibration_table(data, "calibration")
    assert len(table) == 4
    r = table[(table["density"] == 20.0) & (table["method"] == "rules_only")].iloc[0]
    assert r["avg_speed_mph"] == pytest.approx(32.0)
    assert r["sensed_vehicles"] == pytest.approx(20.0)
    assert r["sees_ego"] == "False" and r["speed_range"] == "13–21 m/s"
    header, rows = claims.calibration_display(table)
    assert rows[0][:4] == ["5", "13–21 m/s", "True", "6.0"]
    assert rows[0][4] == "48.0 / 0.0 / 0.0" and rows[0][5] == "50.0 / 9.0 / 0.0"


def test_the_report_writes_the_new_sections(store, tmp_path):
    cfg = ReportConfig(
        tracking_uri=store,
        out_dir=str(tmp_path / "report"),
        progress=False,
        bootstrap=BOOT,
        gif=GifConfig(enabled=False),
        log_to_mlflow=False,
        claims_worlds=["default", "hostile"],
        one_at_a_time_worlds=["default", "hostile"],
    )
    result = build_report(cfg)
    md = (result.out_dir / "claims_matrix.md").read_text()
    assert "| hostile | not resolved: −" not in md and "| hostile | not resolved: -0.15" in md
    assert "| C1: P(improvement) |" in md and "(n=4) | 0.25 [" in md
    assert "With 3 seeds or fewer the 95% interval is the range of the seeds' differences" in md
    csv_header = result.files["claims_csv"].read_text().splitlines()[0]
    assert csv_header.endswith(",verdict,poi,poi_low,poi_high")
    assert json.dumps(sorted(result.matrix["world"].unique())) == '["default", "hostile"]'
    for key in ("claims_png", "worlds_png", "calibration_png", "calibration_md", "worlds_csv"):
        assert result.files[key].exists(), key
    page = (result.out_dir / "index.html").read_text()
    assert "Claims matrix" in page and "One assumption at a time" in page and "Calibration" in page


def test_the_baselines_in_a_world_change_no_claim_and_no_row(data):
    """The claims sweep tests keep_lane and mobil in every world too: the claims matrix and the
    one-at-a-time table read only their own methods' runs."""
    worlds = ["default", "hostile"]
    before = claims.claims_matrix(data, worlds, EXPERIMENTS, BOOT)
    table = claims.world_table(data, worlds, EXPERIMENTS, BOOT)
    runs, eps = [data.runs], [data.episodes]
    for world in worlds:
        for method in ("keep_lane", "mobil"):
            for s in SEEDS:
                rid = f"{world}-{method}-{s}"
                run = data.runs[data.runs["stage"] == "test"].iloc[[0]].copy()
                run[["run_id", "world", "method", "seed", "experiment"]] = [
                    rid,
                    world,
                    method,
                    s,
                    "claims",
                ]
                runs.append(run)
                absurd = pd.DataFrame(episodes(1.0, 999.0, 10)).assign(run_id=rid)
                eps.append(absurd.assign(step=range(N)))
    more = RunData(pd.concat(runs, ignore_index=True), pd.concat(eps, ignore_index=True), "x")
    pd.testing.assert_frame_equal(claims.claims_matrix(more, worlds, EXPERIMENTS, BOOT), before)
    pd.testing.assert_frame_equal(claims.world_table(more, worlds, EXPERIMENTS, BOOT), table)


def test_a_world_whose_options_act_only_through_the_filter_stands_on_the_defaults_dqn_runs(
    tmp_path,
):
    """gap_rule's world for DQN (filter off) is the default world bit for bit, and its runs hash
    as the default's, so the sweep never makes its own: the table shows the default's runs,
    marked, without a difference. A world with any other option gets no such stand-in."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("lcbench", artifact_location=(tmp_path / "art").as_uri())
    base = {"env.rules.check": "trajectory", "env.traffic_density": 10.0}
    base["env.reward_overrides"] = {}
    worlds = {
        "default": {},
        "gapped": {"env.rules.check": "gap"},
        "charged": {"env.reward_overrides.charge_vetoed_requests": True},
        "dense": {"env.rules.check": "gap", "env.traffic_density": 20.0},
    }
    for world, options in worlds.items():
        for method in ("dqn", "rule_dqn") if world == "default" else ("rule_dqn",):
            for s in SEEDS:
                params = {**base, **options, "seed": s, "world_name": world}
                if "env.reward_overrides.charge_vetoed_requests" in options:
                    del params["env.reward_overrides"]  # a non-empty mapping is flattened
                if world != "default":  # a key newer than the default world's runs, at its default
                    params["agent.precision"] = "float32"
                speed = 40.0 + s if method == "dqn" else 30.0
                log(
                    client,
                    exp,
                    world=world,
                    experiment="paper_table" if world == "default" else "one_at_a_time",
                    method=method,
                    seed=s,
                    stage="test",
                    metrics=episodes(speed, 5.0, 0),
                    params=params,
                )
    data = load_runs(uri, progress=False)
    assert claims.world_options(data, "dense", "default", EXPERIMENTS) == {
        "env.rules.check",
        "env.traffic_density",
    }
    table = claims.world_table(data, list(worlds), EXPERIMENTS, BOOT)
    by = {(r["world"], r["method"]): r for r in table.to_dict("records")}
    for world in ("gapped", "charged"):
        dqn = by[(world, "dqn")]
        assert dqn["runs_of"] == "default" and dqn["n_seeds"] == len(SEEDS)
        assert dqn["avg_speed_mph"] == pytest.approx(by[("default", "dqn")]["avg_speed_mph"])
        assert by[(world, "rule_dqn")]["runs_of"] == world
    assert by[("dense", "dqn")]["n_seeds"] == 0 and by[("dense", "dqn")]["runs_of"] == "dense"
    assert not claims.stands_in(data, "gapped", "rule_dqn", EXPERIMENTS)
    _, rows = claims.world_display(table)
    shown = {(r[0], r[1]): r for r in rows}
    assert "default's runs" in shown[("gapped", "DQN")][2]
    assert "Δ" not in shown[("gapped", "DQN")][3] and "Δ" in shown[("gapped", "Rule-based DQN")][3]


def test_the_precision_section_pairs_bfloat16_runs_with_the_default_worlds_float32(tmp_path):
    """bfloat16's runs (experiment precision) stand beside the paper table's float32 runs of the
    same method and seed: their paired difference, and no effect on the paper table."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("lcbench", artifact_location=(tmp_path / "art").as_uri())
    for world, experiment in (("default", "paper_table"), ("bfloat16", "precision")):
        for method in ("dqn", "rule_dqn"):
            if (world, method) == ("bfloat16", "rule_dqn"):
                continue  # not run yet: its row says so
            for s in SEEDS:
                faster = 1.5 if world == "bfloat16" else 0.0
                crashes = 2 if world == "bfloat16" and s == 0 else 0
                log(
                    client,
                    exp,
                    world=world,
                    experiment=experiment,
                    method=method,
                    seed=s,
                    stage="test",
                    metrics=episodes(40.0 + s + faster, 10.0 + s, crashes),
                    params={"agent.precision": "bfloat16"} if world == "bfloat16" else None,
                )
    cfg = ReportConfig(
        tracking_uri=uri,
        out_dir=str(tmp_path / "report"),
        progress=False,
        bootstrap=BOOT,
        gif=GifConfig(enabled=False),
        log_to_mlflow=False,
    )
    result = build_report(cfg)
    by = {(r["world"], r["method"]): r for r in result.precision.to_dict("records")}
    dqn = by[("bfloat16", "dqn")]
    assert dqn["n_seeds"] == len(SEEDS) and dqn["runs_of"] == "bfloat16"
    assert dqn["avg_speed_mph_delta"] == pytest.approx(1.5)
    assert dqn["safety_rate_delta"] == pytest.approx(-0.2 / len(SEEDS))
    assert dqn["lane_changes_delta"] == pytest.approx(0.0)
    assert by[("bfloat16", "rule_dqn")]["n_seeds"] == 0
    paper = result.paper.set_index("method")
    assert paper.loc["dqn", "n_seeds"] == len(SEEDS)
    assert paper.loc["dqn", "avg_speed_mph"] == pytest.approx(40.0 + np.mean(SEEDS))
    md = (result.out_dir / "precision.md").read_text()
    assert "| bfloat16 | DQN | 4 |" in md and "Δ +1.5 [+1.5, +1.5]" in md
    assert "| bfloat16 | Rule-based DQN | 0 | no runs" in md
    assert result.files["precision_png"].exists()
    assert "Precision: bfloat16 against float32" in (result.out_dir / "index.html").read_text()
