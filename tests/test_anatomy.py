"""The collision anatomy (lcbench.anatomy): hand-placed scenes for each kind, a real replay of
colliding laps (exact, and refused where the logged lap differs), the env read back from a
run's params, and `pipelines.anatomy` against a real SQLite store."""

from __future__ import annotations

import csv
import dataclasses
import logging
import types

import numpy as np
import pytest

from lcbench import tracking
from lcbench.agents.evaluate import run_episodes
from lcbench.agents.policies import BASELINES
from lcbench.anatomy import (
    KINDS,
    AnatomyConfig,
    Contact,
    EgoState,
    RunAnatomy,
    check_anatomy_config,
    classify,
    collision_anatomy,
    env_config_of,
    read_contacts,
    replay_run,
    tally,
)
from lcbench.config import Config, ConfigError, validate
from lcbench.env import EnvConfig
from lcbench.env.traffic import TrafficSnapshot, lane_of
from lcbench.report.data import run_options
from lcbench.stages import evaluate_stage
from lcbench.tracking.identity import flatten

pytestmark = pytest.mark.filterwarnings("ignore:(?s).*is validated against ConfigStore schema")

WIDTH = 4.0
POLYGON_REACH = (5.0, 2.0)


def scene(*cars: tuple[float, float, float]) -> TrafficSnapshot:
    """Traffic cars at (x, y, speed)."""
    x, y, speed = (np.array(v, dtype=float) for v in zip(*cars, strict=True))
    return TrafficSnapshot(x, y, speed, lane_of(y, WIDTH, 3), np.full(len(x), 5.0))


def ego(y: float = 4.0, target_lane: int = 1, speed: float = 15.0) -> EgoState:
    return EgoState(100.0, y, speed, target_lane, POLYGON_REACH)


def kind_of(state: EgoState, snap: TrafficSnapshot) -> str:
    (contact,) = classify(state, snap, WIDTH, 3)
    return contact.kind


@pytest.mark.parametrize(
    ("state", "car", "kind"),
    [
        (ego(), (95.2, 4.0, 20.0), "rear_in_lane"),  # a faster follower in the ego's lane
        (ego(), (98.0, 6.0, 15.0), "other_cut_in"),  # a car half in the ego's lane
        (ego(y=5.5, target_lane=2), (95.5, 8.0, 20.0), "ego_cut_in"),  # into the next lane
        (ego(y=5.5, target_lane=2), (105.2, 8.0, 10.0), "ahead_changing"),
        (ego(y=5.5, target_lane=2), (104.0, 6.5, 10.0), "both_changing"),
        (ego(), (105.1, 4.0, 0.2), "ahead_stopped"),  # a wreck braked to a stop
        (ego(), (105.1, 4.0, 10.0), "ahead_in_lane"),
        (ego(), (101.0, 4.0, 15.0), "side_in_lane"),
        (ego(), (100.0, 12.0, 15.0), "none_near"),  # two lanes away
    ],
)
def test_each_kind_in_a_hand_placed_scene(state, car, kind):
    assert kind_of(state, scene(car)) == kind


def test_the_touched_car_is_the_nearest_in_units_of_the_contact_reach():
    """A car 5.2 m ahead in the lane is nearer in reach (1.04) than one alongside in the next
    lane (4 m across: 2.0), though its centre is further away (5.2 m against 4.0 m)."""
    snap = scene((100.0, 8.0, 15.0), (105.2, 4.0, 10.0))
    assert kind_of(ego(), snap) == "ahead_in_lane"
    two = classify(ego(), snap, WIDTH, 3, count=2)
    assert [c.kind for c in two] == ["ahead_in_lane", "side_in_lane"]
    assert classify(ego(), scene((90.0, 4.0, 1.0)), WIDTH, 3, count=2)[1].kind == "none_near"
    assert two[0].closing_mps == pytest.approx(5.0) and two[0].dx == pytest.approx(5.2)


def _colliding_world() -> EnvConfig:
    """Traffic that does not yield on a short lap: keeping the lane collides in laps 0 and 2
    of seed 0's six test laps."""
    return EnvConfig(lap_length_m=800.0, traffic_sees_ego=False)


def test_a_replay_drives_the_colliding_laps_again_exactly_and_classifies_each_collision():
    world = _colliding_world()
    records = run_episodes(world, BASELINES["keep_lane"], 0, 6, progress=False)
    logged = {r["episode"]: r for r in records}
    colliding = [e for e, r in logged.items() if r["collisions"]]
    assert colliding, "the scene must collide"
    replay = replay_run(world, BASELINES["keep_lane"], 0, logged)
    assert replay.mismatch is None
    assert replay.episodes == colliding
    assert [len(c) for c in replay.contacts] == [logged[e]["collisions"] for e in colliding]
    kinds = tally([c for lap in replay.contacts for c in lap])
    assert sum(kinds.values()) == sum(logged[e]["collisions"] for e in colliding)
    # an ego that keeps its lane never changes lanes into anything
    assert kinds["ego_cut_in"] == kinds["ahead_changing"] == kinds["both_changing"] == 0
    # every kind, in KINDS' order, counted from the contacts themselves: here both collisions
    # (laps 0 and 2) are traffic cutting into the lane of an ego that does not yield
    contacts = [c.kind for lap in replay.contacts for c in lap]
    assert list(kinds) == list(KINDS)
    assert kinds == {kind: contacts.count(kind) for kind in KINDS}
    assert kinds == {**dict.fromkeys(KINDS, 0), "other_cut_in": 2}
    assert tally([]) == dict.fromkeys(KINDS, 0)


def test_a_replay_that_logs_other_values_than_the_run_is_refused():
    world = _colliding_world()
    records = run_episodes(world, BASELINES["keep_lane"], 0, 3, progress=False)
    logged = {r["episode"]: dict(r) for r in records}
    first = next(e for e, r in logged.items() if r["collisions"])
    logged[first]["lane_changes"] += 1
    replay = replay_run(world, BASELINES["keep_lane"], 0, logged)
    assert replay.mismatch.startswith(f"test lap {first}: replayed lane_changes=")


def test_the_env_is_read_back_from_a_runs_params():
    cfg = Config()
    cfg.env = dataclasses.replace(
        cfg.env,
        traffic_sees_ego=False,
        struck_cars_stay=True,
        collision_shape="box",
        traffic_speed_range=[18.0, 24.0],
        reward_overrides={"r_co": -20.0},
        ego_speed_rule="original_code",
    )
    cfg.env.rules.check = "both"
    params = flatten(dataclasses.asdict(validate(cfg)))
    assert env_config_of(run_options(params)) == cfg.env
    assert env_config_of(run_options(flatten(dataclasses.asdict(Config())))) == EnvConfig()
    assert env_config_of({}, "sumo").traffic_core == "sumo"


def _colliding_test_run(tmp_path):
    """A real SQLite store with keep_lane's 3 test laps in the colliding world: (uri, result)."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = tracking.connect(uri)
    exp_id = tracking.ensure_experiment(client, "lcbench", uri)
    cfg = Config()
    cfg.method.name, cfg.progress = "keep_lane", False
    cfg.env = _colliding_world()
    cfg.test.episodes = 3
    cfg.tracking.uri = uri
    labels = tracking.run_labels(validate(cfg))
    return uri, evaluate_stage(cfg, client, exp_id, labels, progress=False)


def test_the_command_writes_the_table_csv_and_figure_from_a_real_store(tmp_path, run_pipeline):
    uri, result = _colliding_test_run(tmp_path)
    collisions = sum(r["collisions"] for r in result.records)
    assert collisions > 0
    out = tmp_path / "reports"
    proc = run_pipeline(
        "pipelines.anatomy",
        f"tracking_uri={uri}",
        f"out_dir={out}",
        "experiments=[adhoc]",
        "progress=false",
    )
    assert proc.returncode == 0, proc.stderr
    n = int(collisions)
    assert f"{n} of {n} test collisions replayed and classified" in proc.stdout
    rows = list(csv.DictReader((out / "collisions.csv").open()))
    assert len(rows) == n and {r["method"] for r in rows} == {"keep_lane"}
    assert {r["run_id"] for r in rows} == {result.run_id}
    table = (out / "collisions.md").read_text()
    assert "| default | Keep lane | 1 | 3 |" in table
    assert (out / "figures" / "collisions.png").stat().st_size > 0


def test_a_run_without_its_policy_keeps_an_earlier_replays_classification(
    tmp_path, monkeypatch, caplog
):
    """A store imported from the archive holds no policies: the committed collisions.csv keeps
    their runs classified, only where the earlier file has all of a run's collisions."""
    import lcbench.anatomy as anatomy

    uri, _ = _colliding_test_run(tmp_path)
    first = AnatomyConfig(tracking_uri=uri, out_dir=str(tmp_path / "a"), experiments=["adhoc"])
    first.progress = False
    (replayed,) = collision_anatomy(first)
    anatomy.write_anatomy(first, [replayed])
    earlier = tmp_path / "a" / "collisions.csv"
    (read,) = read_contacts(earlier).values()
    assert [(e, c.kind) for e, c in read] == [(e, c.kind) for e, c in replayed.contacts]
    for (_, c), (_, r) in zip(read, replayed.contacts, strict=True):  # written to 3 decimals
        assert c.dx == pytest.approx(r.dx, abs=5e-4) and c.dy == pytest.approx(r.dy, abs=5e-4)

    missing = f"{anatomy.NO_POLICY} (no policy)"
    monkeypatch.setattr(anatomy, "_policy", lambda client, run: (None, missing))
    again = dataclasses.replace(first, earlier=str(earlier), out_dir=str(tmp_path / "b"))
    caplog.set_level(logging.INFO, logger="lcbench.anatomy")
    (carried,) = collision_anatomy(again)
    assert carried.carried and carried.skipped is None
    summary = "train policies not in this store: 1 run, 1 carried from the earlier file, 0 not"
    assert [r.getMessage() for r in caplog.records if r.name == "lcbench.anatomy"] == [
        f"{summary} replayed (each one's MLflow detail at DEBUG)"
    ]
    assert carried.contacts == read
    anatomy.write_anatomy(again, [carried])
    assert (tmp_path / "b" / "collisions.csv").read_text() == earlier.read_text()
    n = replayed.collisions
    assert (
        f"Of the replayed collisions, {n} (of 1 run whose policy is not in the store read)"
        in (tmp_path / "b" / "collisions.md").read_text()
    )

    rows = earlier.read_text().splitlines()
    earlier.write_text("\n".join(rows[:-1]) + "\n")  # one collision short: not carried
    caplog.clear()
    (short,) = collision_anatomy(again)
    assert not short.carried and short.contacts == []
    assert "1 run, 0 carried from the earlier file, 1 not replayed" in caplog.text
    assert short.skipped == f"{missing}; the earlier file has {n - 1} of its {n}"
    without = dataclasses.replace(again, earlier=None)
    assert collision_anatomy(without)[0].skipped == missing


def test_a_train_run_without_its_policy_is_named_without_this_stores_run_ids(tmp_path):
    """An archive import renumbers train runs, so the report's reason must not name them."""
    import lcbench.anatomy as anatomy

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = tracking.connect(uri)
    train = client.create_run(tracking.ensure_experiment(client, "lcbench", uri)).info.run_id
    run = types.SimpleNamespace(method="dqn", seed="0", train_run_id=train)
    policy, why = anatomy._policy(client, run)
    assert policy is None
    assert why == "its train run's policy is not in this store" and train not in why


def test_the_csv_writes_a_value_within_rounding_of_zero_without_a_sign(tmp_path):
    import lcbench.anatomy as anatomy

    contact = Contact("other_cut_in", 4.2, -0.0004, -1e-9, 20.0)
    entry = RunAnatomy("no_yield", "dqn", 0, "r", 1, 1, [(0, contact)])
    cfg = AnatomyConfig(out_dir=str(tmp_path))
    anatomy.write_anatomy(cfg, [entry])
    (row,) = csv.DictReader((tmp_path / "collisions.csv").open())
    assert (row["dx_m"], row["dy_m"], row["closing_mps"]) == ("4.200", "0.000", "0.000")


def test_names_that_are_not_lcbench_s_are_refused_naming_the_key():
    with pytest.raises(ConfigError, match="methods: 'bogus' is not a method"):
        check_anatomy_config(AnatomyConfig(methods=["bogus"]))
    with pytest.raises(ConfigError, match="experiments"):
        check_anatomy_config(AnatomyConfig(experiments=["../up"]))
    with pytest.raises(ConfigError, match="earlier: '/no/such.csv' is not a file"):
        check_anatomy_config(AnatomyConfig(earlier="/no/such.csv"))
    check_anatomy_config(AnatomyConfig())
