"""The published code's world as options (docs/paper.md, "The code as it ran"): each option in
a hand-placed scene where it changes the outcome, on every traffic core that has it.

Expectations are worked out here from the code's rules, never read back from the env.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from scenes import DT, KEEP, LEFT, RIGHT, Recorder, make, scene

from lcbench import tracking
from lcbench.config import Config
from lcbench.env import LaneChangeEnv
from lcbench.env.config import FILTER_ONLY_KEYS
from lcbench.env.ego import code_leader
from lcbench.errors import ConfigError

CORES = ["fast", "highway_env"]
CODE_RULE = {"ego_speed_rule": "original_code"}


def drive(env, actions) -> Recorder:
    rec = Recorder(env)
    for action in actions:
        env.step(action)
    return rec


# --------------------------------------------------------------------------- the ego's speed rule
@pytest.mark.parametrize("core", CORES)
def test_the_code_rule_acts_one_second_late_through_its_planned_path(core):
    env = make(traffic_core=core, **CODE_RULE)
    scene(env, ego_lane=1, ego_speed=15.0)
    rec = drive(env, [KEEP, KEEP])
    # The path planned before the first decision holds the speed; the speed-up decided at the
    # first step acts 15 steps (1 s) later, at 5 m/s^2.
    np.testing.assert_allclose(rec.speed[:15], 15.0, atol=1e-12)
    np.testing.assert_allclose(rec.speed[15:30], 15.0 + 5.0 * DT * np.arange(1, 16), atol=1e-9)
    now = make(traffic_core=core, ego_actuation_lag_s=0.0, **CODE_RULE)
    scene(now, ego_lane=1, ego_speed=15.0)
    rec = drive(now, [KEEP])
    np.testing.assert_allclose(rec.speed, 15.0 + 5.0 * DT * np.arange(1, 16), atol=1e-9)


@pytest.mark.parametrize("core", CORES)
@pytest.mark.parametrize("lead_speed, final_speed", [(16.0, 15.0), (14.0, 15.0 - 15 * 5.0 * DT)])
def test_the_code_rule_holds_behind_a_faster_car_and_brakes_behind_a_slower_one(
    core, lead_speed, final_speed
):
    env = make(traffic_core=core, **CODE_RULE)
    scene(env, ego_lane=1, ego_speed=15.0, cars=[(12.0, 1, lead_speed)])
    rec = drive(env, [KEEP, KEEP])
    np.testing.assert_allclose(rec.speed[:15], 15.0, atol=1e-12)  # the planned path: hold
    assert rec.speed[29] == pytest.approx(final_speed, abs=1e-9)
    # lcbench's rule brakes at once behind both (7 m bumper to bumper, under half of 20 m)
    ours = make(traffic_core=core)
    scene(ours, ego_lane=1, ego_speed=15.0, cars=[(12.0, 1, lead_speed)])
    assert drive(ours, [KEEP]).speed[0] == pytest.approx(15.0 - 5.0 * DT)


@pytest.mark.parametrize("core", CORES)
@pytest.mark.parametrize(
    "dx, lead_speed, code_brakes, ours_brakes",
    [
        (22.0, 14.5, False, True),  # 17 m bumper to bumper, but 22 m (21.5 m in 1 s) centres
        (25.0, 5.0, True, False),  # 25 m now, 15 m at the end of the 1 s planned path
        (19.0, 14.0, True, True),  # within 20 m either way
    ],
)
def test_the_code_rule_measures_centre_to_centre_now_or_at_the_end_of_the_path(
    core, dx, lead_speed, code_brakes, ours_brakes
):
    env = make(traffic_core=core, **CODE_RULE)
    scene(env, ego_lane=1, ego_speed=15.0, cars=[(dx, 1, lead_speed)])
    speed = drive(env, [KEEP, KEEP]).speed
    assert speed[14] == 15.0  # the plan made before the scene holds the speed
    assert speed[15] == pytest.approx(15.0 - 5.0 * DT if code_brakes else 15.0 + 5.0 * DT)
    ours = make(traffic_core=core)
    scene(ours, ego_lane=1, ego_speed=15.0, cars=[(dx, 1, lead_speed)])
    first = drive(ours, [KEEP]).speed[0]
    assert first == pytest.approx(15.0 - 5.0 * DT if ours_brakes else 15.0 + 5.0 * DT)


@pytest.mark.parametrize("core", CORES)
def test_the_code_rule_looks_at_the_target_lane_only(core):
    # A slow car 15 m ahead in the ego's lane while the ego changes into an empty lane: the
    # code's rule speeds up (once its plan catches up); lcbench's brakes from the first step.
    cars = [(15.0, 1, 10.0)]
    env = make(traffic_core=core, **CODE_RULE)
    scene(env, ego_lane=1, ego_speed=15.0, cars=cars)
    env.step(RIGHT)
    assert env.vehicle.target_lane_index[2] == 2
    speeds = Recorder(env).speed
    env.step(KEEP)
    assert speeds[0] > 15.0
    ours = make(traffic_core=core)
    scene(ours, ego_lane=1, ego_speed=15.0, cars=cars)
    assert drive(ours, [RIGHT]).speed[0] == pytest.approx(15.0 - 5.0 * DT)


def test_the_code_leader_is_per_ego_and_per_lane():
    ego_x, speed, target = np.array([0.0, 100.0]), np.array([15.0, 15.0]), np.array([1, 2])
    car_x = np.array([[10.0, 30.0, 110.0], [10.0, 30.0, 110.0]])
    car_v = np.full((2, 3), 20.0)
    lanes = np.array([[1, 1, 2], [1, 1, 2]])
    valid = np.array([[True, True, False], [False, False, True]])  # each ego sees its own lap
    ahead, lead = code_leader(ego_x, speed, target, car_x, car_v, lanes, valid, 20.0, 1.0)
    assert ahead.tolist() == [True, True] and lead.tolist() == [20.0, 20.0]
    valid[1, 2] = False
    ahead, _ = code_leader(ego_x, speed, target, car_x, car_v, lanes, valid, 20.0, 1.0)
    assert ahead.tolist() == [True, False]


# --------------------------------------------------------------------------- struck cars stay
CASCADE = [  # a pair touching in lane 0, a fast car 28 m behind it, lane 1 blocked beside it
    (60.0, 0, 15.0),
    (63.0, 0, 15.0),
    (32.0, 0, 30.0),
    (33.0, 1, 30.0),
]


@pytest.mark.parametrize("core", CORES)
@pytest.mark.parametrize("stay, collisions", [(False, 1), (True, 2)])
def test_a_struck_car_that_stays_causes_a_cascade_counted_once(core, stay, collisions):
    env = make(traffic_core=core, lap_length_m=2000.0, struck_cars_stay=stay)
    scene(env, ego_lane=2, ego_speed=15.0, cars=CASCADE)
    counted = []
    for _ in range(60):  # 4 s
        counted += env.traffic.step(env.dt).traffic_collision_x
    assert len(counted) == collisions
    snap = env.traffic.snapshot()
    if stay:  # the three cars of lane 0 are wrecks that braked (almost) to a stop
        assert sorted(snap.speed[snap.lane == 0]) == pytest.approx([0.25, 0.26, 1.32], abs=0.01)
    else:  # the pair left the road; the fast car drove on
        assert not (snap.speed[snap.lane == 0] < 5.0).any()


@pytest.mark.parametrize("core", CORES)
@pytest.mark.parametrize("stay, chain", [(False, 1), (True, 2)])
def test_a_cascade_behind_the_ego_after_its_lane_change_is_a_chain_collision(core, stay, chain):
    env = make(traffic_core=core, lap_length_m=2000.0, struck_cars_stay=stay)
    behind = [(dx - 100.0, lane, speed) for dx, lane, speed in CASCADE]  # in the chain zone
    scene(env, ego_lane=2, ego_speed=15.0, cars=behind)
    total = 0
    for action in (LEFT, KEEP, KEEP):
        total += env.step(action)[-1]["chain_collisions"]
    assert total == chain


def test_the_wreck_stays_until_it_drops_out_of_the_window():
    env = make(lap_length_m=2000.0, struck_cars_stay=True, traffic_window_m=[-60.0, 120.0])
    scene(env, ego_lane=2, ego_speed=20.0, cars=[(30.0, 0, 15.0), (33.0, 0, 15.0)])
    env.traffic.step(env.dt)
    wrecks = lambda: int((env.traffic.snapshot().speed < 5.0).sum())  # noqa: E731
    for _ in range(60):
        env.traffic.step(env.dt)
    assert wrecks() == 2  # 4 s later, 40 m behind the ego
    for _ in range(60):
        env.traffic.step(env.dt)
    assert wrecks() == 0  # more than 60 m behind: recycled ahead as new cars


# --------------------------------------------------------------------------- collision shape
@pytest.mark.parametrize(
    "shape, cars, ego_dy, hit",
    [
        ("polygon", [(5.3, 1, 15.0)], 0.0, False),  # 0.3 m bumper to bumper
        ("box", [(5.3, 1, 15.0)], 0.0, True),  # |dx| < 5.5 m
        ("polygon", [(0.0, 2, 15.0)], 1.8, False),  # side by side, 2.2 m centre to centre
        ("box", [(0.0, 2, 15.0)], 1.8, True),  # |dy| < 2.5 m
        ("box", [(5.6, 1, 15.0)], 0.0, False),
        ("box", [(0.0, 2, 15.0)], 1.4, False),  # 2.6 m
    ],
)
def test_the_codes_collision_box(shape, cars, ego_dy, hit):
    env = make(collision_shape=shape)
    scene(env, ego_lane=1, ego_speed=15.0, cars=cars, ego_dy=ego_dy)
    assert (env.traffic.step(env.dt).ego_collisions > 0) == hit


# --------------------------------------------------------------------------- traffic sees the ego
@pytest.mark.parametrize(
    "cars, ego_speed",
    [
        ([(-30.0, 1, 25.0)], 2.0),  # IDM: a fast car closing in on a slow ego from behind
        ([(0.0, 2, 15.0, 25.0), (15.0, 2, 10.0)], 15.0),  # MOBIL: held up beside the ego
    ],
    ids=["idm", "mobil"],
)
@pytest.mark.parametrize("sees, collides", [(True, False), (False, True)])
def test_traffic_that_does_not_see_the_ego_runs_into_it(cars, ego_speed, sees, collides):
    env = make(lap_length_m=2000.0, traffic_sees_ego=sees)
    scene(env, ego_lane=1, ego_speed=ego_speed, cars=cars)
    hits = sum(env.traffic.step(env.dt).ego_collisions for _ in range(60))
    assert (hits > 0) == collides


# --------------------------------------------------------------------------- the gap rule
@pytest.mark.parametrize(
    "dx, gap_allows, trajectory_allows",
    [
        (-25.0, False, True),  # 25 m behind at the same speed: inside 30 m, never within 8 m
        (-29.99, False, True),  # just inside 30 m behind
        (-30.0, True, True),  # 30 m behind is not "within" (gap > -30 vetoes)
        (-30.01, True, True),
        (-31.0, True, True),
        (24.0, False, True),
        (24.99, False, True),  # just inside 25 m ahead
        (25.0, True, True),  # 25 m ahead is not "within" (gap < 25 vetoes)
        (25.01, True, True),
        (26.0, True, True),
        (6.0, False, False),  # both refuse a car alongside
    ],
)
@pytest.mark.parametrize("core", CORES)
def test_the_gap_rule_beside_the_trajectory_filter(core, dx, gap_allows, trajectory_allows):
    for check, allows in (
        ("gap", gap_allows),
        ("trajectory", trajectory_allows),
        ("both", gap_allows and trajectory_allows),
    ):
        env = make(traffic_core=core, rules={"enabled": True, "check": check})
        scene(env, ego_lane=1, ego_speed=15.0, cars=[(dx, 2, 15.0), (40.0, 1, 15.0)])
        assert env.rule_filter_allows(2) == allows, check
        info = env.step(RIGHT)[-1]
        assert info["rule_vetoed"] == (not allows) and info["lane_changed"] == allows, check


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize("key, value", [("traffic_sees_ego", False), ("collision_shape", "box")])
def test_an_option_a_core_does_not_have_is_refused(key, value):
    with pytest.raises(ConfigError, match=f"{key}.*traffic_core=fast only"):
        make(traffic_core="highway_env", **{key: value})


def test_the_options_defaults_are_todays_world():
    env = make()
    p = env.params
    assert p.ego_speed_rule == "lcbench" and p.traffic_sees_ego and not p.struck_cars_stay
    assert p.collision_shape == "polygon" and p.rules.check == "trajectory"


# --------------------------------------------------------------------------- filter-only keys
FILTER_SETTINGS = {
    "rules": {"check": "both", "threshold_m": 30.0, "horizon_steps": 20, "gap_ahead_m": 80.0},
    "reward_overrides": {"charge_vetoed_requests": True},
}


def lap_record(enabled: bool, **config) -> list:
    """Every step's observation, reward and info of a seeded lap under seeded random requests."""
    rules = {**config.pop("rules", {}), "enabled": enabled}
    env = LaneChangeEnv(config={"lap_length_m": 1500.0, "rules": rules, **config})
    obs, _ = env.reset(seed=3)
    actions = np.random.default_rng(3).integers(0, 3, size=400)
    record = [obs]
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(int(action))
        record.append((obs, reward, sorted(info.items(), key=lambda kv: kv[0])))
        if terminated or truncated:
            break
    return record


def same(a, b) -> bool:
    return pickle.dumps(a) == pickle.dumps(b)


def test_the_filter_only_keys_cannot_change_a_lap_with_the_filter_off():
    """FILTER_ONLY_KEYS is why a DQN run in gap_rule's or charge_vetoed's world hashes as the
    default world's (acting_values): with the filter off they leave a lap bit for bit as it is;
    with it on, the same settings change it (so the lap does request vetoed changes)."""
    assert {f"rules.{k}" for k in FILTER_SETTINGS["rules"]} <= set(FILTER_ONLY_KEYS)
    assert same(lap_record(False), lap_record(False, **FILTER_SETTINGS))
    assert not same(lap_record(True), lap_record(True, **FILTER_SETTINGS))


def test_a_config_that_differs_only_in_filter_only_keys_is_the_same_run_with_the_filter_off():
    def hashes(method: str, **env) -> tuple[str, str]:
        cfg = Config()
        cfg.method.name = method
        cfg.env.rules.enabled = method == "rule_dqn"
        for key, value in env.items():
            group, name = key.split(".")
            if group == "rules":
                setattr(cfg.env.rules, name, value)
            else:
                cfg.env.reward_overrides[name] = value
        return tracking.config_hash(cfg), tracking.config_hash(cfg, "test")

    for key, value in [
        ("rules.check", "gap"),
        ("rules.gap_behind_m", 10.0),
        ("rules.threshold_m", 3.0),
        ("reward_overrides.charge_vetoed_requests", True),
    ]:
        assert hashes("dqn", **{key: value}) == hashes("dqn"), key
        assert hashes("rule_dqn", **{key: value}) != hashes("rule_dqn"), key
    assert hashes("dqn", **{"reward_overrides.r_co": -20.0}) != hashes("dqn")
