"""The report's transfer section, from a real MLflow store whose test runs have known per-seed
values: each transfer test paired with the test of the same train run in its own traffic, the
differences worked out here."""

from __future__ import annotations

import numpy as np
import pytest
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

from lcbench.errors import ConfigError
from lcbench.report import transfer
from lcbench.report.build import GifConfig, ReportConfig, build_report, check_report_config
from lcbench.report.data import current_semantics, load_runs
from lcbench.report.tables import BootstrapConfig

SEEDS = (0, 1, 2, 3)
N = 10
OFFSETS = np.array([2, -1, 0, 3, -3, 1, -2, 0, -1, 1])  # sum 0: a seed's mean is its base value
BOOT = BootstrapConfig(n_resamples=2000, seed=0)
HOME = ["paper_table", "claims"]
CORE = {"default": "fast", "sumo": "sumo"}


def log(client, exp, *, world, experiment, method, seed, stage, metrics=None, **tags):
    all_tags = {
        "lcbench.method": method,
        "lcbench.reward": "paper",
        "lcbench.rules": "on" if method != "dqn" else "off",
        "lcbench.seed": str(seed),
        "lcbench.stage": stage,
        "lcbench.experiment": experiment,
        "lcbench.world": world,
        "lcbench.semantics": current_semantics(method),
        **{f"lcbench.{k}": v for k, v in tags.items()},
    }
    rid = client.create_run(exp, tags=all_tags).info.run_id
    client.set_tag(rid, "lcbench.config_hash", rid)
    batch = [
        Metric(f"{stage}/{k}", float(v), 1000 + i, i)
        for k, vs in (metrics or {}).items()
        for i, v in enumerate(vs)
    ]
    params = [Param("env.traffic_core", CORE[world]), Param("test.traffic_core", "None")]
    client.log_batch(rid, metrics=batch, params=params)
    client.set_terminated(rid, "FINISHED")
    return rid


def episodes(speed, lanes, crash_episodes):
    return {
        "avg_speed_mph": speed + 0.1 * OFFSETS,
        "lane_changes": lanes + OFFSETS,
        "collisions": [1.0 if i < crash_episodes else 0.0 for i in range(N)],
        "chain_collisions": [0.0] * N,
        "distance_m": [5000.0] * N,
    }


# (world, method, side): seed -> (speed, lane changes, crash episodes of 10)
VALUES = {
    ("default", "dqn", "home"): lambda s: (40.0 + s, 30.0, s),
    ("default", "dqn", "away"): lambda s: (45.0, 20.0 + s, 0),
    ("default", "rule_dqn", "home"): lambda s: (41.0, 10.0, 0),
    ("default", "rule_dqn", "away"): lambda s: (41.0 - s, 12.0, 0),
    ("sumo", "dqn", "home"): lambda s: (46.0, 15.0, 0),
    ("sumo", "dqn", "away"): lambda s: (40.0, 25.0 + 2 * s, (2, 0, 1, 1)[s]),
}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("transfer")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("lcbench", artifact_location=(root / "art").as_uri())
    away_core = {"default": "sumo", "sumo": "fast"}
    for world, method in {(w, m) for w, m, _ in VALUES}:
        home_experiment = "paper_table" if world == "default" else "claims"
        for s in SEEDS:
            who = {"world": world, "method": method, "seed": s}
            train = log(client, exp, experiment=home_experiment, stage="train", **who)
            if (world, method, s) == ("default", "dqn", 0):
                # an older transfer test of the same train run: the newer one counts
                log(
                    client,
                    exp,
                    experiment="transfer",
                    stage="test",
                    metrics=episodes(1.0, 999.0, 10),
                    train_run_id=train,
                    test_core=away_core[world],
                    **who,
                )
            for side, experiment in (("home", home_experiment), ("away", "transfer")):
                if (world, method, s, side) == ("sumo", "dqn", 3, "home"):
                    continue  # a seed without its home test is not paired
                tags = {"train_run_id": train}
                if side == "away":
                    tags["test_core"] = away_core[world]
                metrics = episodes(*VALUES[world, method, side](s))
                log(
                    client, exp, experiment=experiment, stage="test", metrics=metrics, **tags, **who
                )
            if (world, method, s) == ("default", "dqn", 1):
                # tested elsewhere too: a home test outside the report's experiments, and a
                # transfer test outside its transfer experiments; neither counts
                absurd = episodes(1.0, 999.0, 10)
                log(
                    client,
                    exp,
                    experiment="adhoc",
                    stage="test",
                    metrics=absurd,
                    **who,
                    train_run_id=train,
                )
                log(
                    client,
                    exp,
                    experiment="adhoc",
                    stage="test",
                    metrics=absurd,
                    train_run_id=train,
                    test_core="sumo",
                    **who,
                )
    return uri


@pytest.fixture(scope="module")
def table(store):
    data = load_runs(store, progress=False)
    directions = [transfer.Direction.parse(d) for d in ("default:sumo", "sumo:fast")]
    directions.append(transfer.Direction("sumo", "highway_env"))  # no runs
    return transfer.transfer_table(data, directions, HOME, ["transfer"], BOOT)


def row(table, world, core, method):
    return table[
        (table["world"] == world) & (table["test_core"] == core) & (table["method"] == method)
    ].iloc[0]


def test_each_transfer_test_is_paired_with_its_train_runs_own_test(table):
    by_hand = {  # away minus home per seed, from VALUES
        ("default", "sumo", "dqn"): {
            "avg_speed_mph": [45.0 - (40.0 + s) for s in SEEDS],
            "lane_changes": [(20.0 + s) - 30.0 for s in SEEDS],
            "safety_rate": [1.0 - (1 - s / 10) for s in SEEDS],
            "collisions_per_100km": [0.0 - s / 50_000 * 100_000 for s in SEEDS],
        },
        ("default", "sumo", "rule_dqn"): {
            "avg_speed_mph": [-float(s) for s in SEEDS],
            "lane_changes": [2.0] * 4,
            "safety_rate": [0.0] * 4,
        },
        ("sumo", "fast", "dqn"): {  # seed 3 has no home test
            "avg_speed_mph": [-6.0] * 3,
            "lane_changes": [10.0 + 2 * s for s in SEEDS[:3]],
            "safety_rate": [-0.2, 0.0, -0.1],
        },
    }
    for (world, core, method), metrics in by_hand.items():
        r = row(table, world, core, method)
        n = len(next(iter(metrics.values())))
        assert r["n_seeds"] == n and r["seeds"] == ",".join(str(s) for s in SEEDS[:n])
        for key, diffs in metrics.items():
            assert r[f"{key}_delta"] == pytest.approx(np.mean(diffs)), (world, method, key)
            assert r[f"{key}_delta_lo"] <= r[f"{key}_delta"] <= r[f"{key}_delta_hi"]
    r = row(table, "default", "sumo", "dqn")
    assert r["avg_speed_mph_home"] == pytest.approx(41.5) and r["avg_speed_mph_away"] == 45.0
    assert r["train_core"] == "fast" and row(table, "sumo", "fast", "dqn")["train_core"] == "sumo"
    assert r["avg_speed_mph_delta_lo"] < 3.5 < r["avg_speed_mph_delta_hi"]  # resampled seeds


def test_a_direction_without_runs_is_a_no_runs_row(table):
    empty = row(table, "sumo", "highway_env", "dqn")
    assert empty["n_seeds"] == 0 and np.isnan(empty["avg_speed_mph_delta"])
    assert row(table, "sumo", "fast", "rule_dqn")["n_seeds"] == 0
    header, rows = transfer.transfer_display(table)
    assert header[:5] == ["Trained in", "Tested in", "World", "Method", "Seeds"]
    assert rows[0][:5] == ["highway-env", "SUMO", "default", "DQN", "4"]
    assert rows[0][5] == "41.5 [40.5, 42.5] → 45.0 [45.0, 45.0]; Δ +3.5 [+2.5, +4.5]"
    assert rows[-1][5:] == ["no runs"] * 4 and rows[-1][:2] == ["world sumo", "highway-env"]


def test_a_bad_direction_is_one_line():
    for bad in ("default", "default:nope", "../x:sumo"):
        cfg = ReportConfig(transfer_directions=[bad])
        with pytest.raises(ConfigError, match=r"^transfer_directions="):
            check_report_config(cfg)


def test_the_report_writes_the_transfer_section(store, tmp_path):
    cfg = ReportConfig(
        tracking_uri=store,
        out_dir=str(tmp_path / "report"),
        progress=False,
        bootstrap=BOOT,
        gif=GifConfig(enabled=False),
        log_to_mlflow=False,
        claims_experiments=HOME,
    )
    result = build_report(cfg)
    assert len(result.transfer) == 4  # two directions x dqn, rule_dqn
    md = (result.out_dir / "transfer.md").read_text()
    assert md.startswith("# Transfer between simulators")
    assert "| highway-env | SUMO | default | DQN | 4 | 41.5 [40.5, 42.5] → 45.0" in md
    csv_header = result.files["transfer_csv"].read_text().splitlines()[0].split(",")
    assert csv_header[:6] == ["world", "train_core", "test_core", "method", "n_seeds", "seeds"]
    assert "avg_speed_mph_delta_hi" in csv_header
    assert result.files["transfer_png"].stat().st_size > 0
    page = (result.out_dir / "index.html").read_text()
    assert "Transfer between simulators" in page
    assert "Test metrics in the training traffic and in the other" in page  # the figure
