"""The non-learning baselines on hand-placed scenes: rules only (Wang et al.'s rule-based
approach) and MOBIL (highway-env's criterion for the ego), with IDM written out here."""

from __future__ import annotations

import math

import numpy as np
import pytest
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

from lcbench.agents.policies import mobil_policy, rules_only_policy
from lcbench.env import LaneChangeEnv, idm

KEEP, RIGHT, LEFT = 0, 1, 2
EGO_X = 200.0


def scene_env(cars, ego_lane=1, ego_speed=20.0, **config) -> LaneChangeEnv:
    env = LaneChangeEnv(config={"lap_length_m": 400.0, "rules": {"enabled": True}, **config})
    env.reset(seed=0)
    ego = env.vehicle
    ego.position = np.array([EGO_X, ego_lane * 4.0])
    ego.heading, ego.speed = 0.0, ego_speed
    ego.target_lane_index = ("0", "1", ego_lane)
    ego.on_state_update()
    env.traffic.place([(EGO_X + dx, lane, v, v) for dx, lane, v in cars])
    return env


def rules_only(cars, **kw) -> int:
    env = scene_env(cars, **kw)
    return rules_only_policy(env)({})


# --------------------------------------------------------------------------- rules only
SLOW_AHEAD = (30.0, 1, 10.0)  # holds the ego up: 30 m ahead, 10 m/s


def test_rules_only_keeps_its_lane_when_not_held_up():
    assert rules_only([]) == KEEP
    assert rules_only([(60.0, 1, 10.0)]) == KEEP  # beyond the 56 m look-ahead
    assert rules_only([(30.0, 1, 21.7)]) == KEEP  # as fast as the ego wants (22.13 - 0.5)


def test_rules_only_moves_into_the_freer_lane():
    assert rules_only([SLOW_AHEAD, (40.0, 0, 10.0)]) == RIGHT  # right is empty
    assert rules_only([SLOW_AHEAD, (50.0, 2, 10.0), (40.0, 0, 10.0)]) == RIGHT  # 50 > 40
    assert rules_only([SLOW_AHEAD, (35.0, 2, 10.0), (45.0, 0, 10.0)]) == LEFT  # 45 > 35


def test_rules_only_never_moves_into_a_lane_the_filter_forbids():
    alongside_right = (-2.0, 2, 20.0)  # just behind: the right lane is empty ahead
    assert rules_only([SLOW_AHEAD, (40.0, 0, 10.0), alongside_right]) == LEFT
    assert rules_only([SLOW_AHEAD, (20.0, 0, 10.0), alongside_right]) == KEEP  # left no freer
    alongside_left = (-3.0, 0, 20.0)
    assert rules_only([SLOW_AHEAD, alongside_left, alongside_right]) == KEEP


def test_rules_only_asks_the_configured_filter():
    # With a 1 m threshold the car 2 m behind alongside is no longer too close.
    cars = [SLOW_AHEAD, (40.0, 0, 10.0), (-2.0, 2, 20.0)]
    assert rules_only(cars) == LEFT
    rules = {"enabled": True, "threshold_m": 1.0}
    assert rules_only(cars, rules=rules) == RIGHT


def test_rules_only_never_picks_a_lane_off_the_road():
    # Held up in the rightmost lane with the left lane empty: left, never right.
    assert rules_only([(30.0, 2, 10.0)], ego_lane=2) == LEFT
    assert rules_only([(30.0, 0, 10.0)], ego_lane=0) == RIGHT


# --------------------------------------------------------------------------- IDM and MOBIL
def hand_idm(v: float, v0: float, gap: float | None, v_front: float) -> float:
    """IDM with highway-env's constants: a = 3 (1 - (v/v0)^4 - (s*/s)^2),
    s* = 10 + 1.5 v + v (v - v_front) / (2 sqrt(3 * 5)), s centre to centre."""
    a = 3.0 * (1.0 - (v / v0) ** 4)
    if gap is not None:
        s_star = 10.0 + 1.5 * v + v * (v - v_front) / (2.0 * math.sqrt(15.0))
        a -= 3.0 * (s_star / gap) ** 2
    return a


@pytest.mark.parametrize(
    "v, v0, gap, v_front",
    [(20.0, 22.0, 30.0, 15.0), (15.0, 20.0, 60.0, 18.0), (10.0, 21.0, None, 0.0), (0.0, 15, 12, 5)],
)
def test_idm_is_highway_envs_on_a_hand_built_pair(v, v0, gap, v_front):
    network = RoadNetwork()
    network.add_lane("0", "1", StraightLane([0.0, 0.0], [1000.0, 0.0], speed_limit=30.0))
    road = Road(network=network, np_random=np.random.default_rng(0))
    lane = network.get_lane(("0", "1", 0))
    follower = IDMVehicle(road, lane.position(100.0, 0), speed=v, target_speed=v0)
    leader = None
    if gap is not None:
        leader = IDMVehicle(road, lane.position(100.0 + gap, 0), speed=v_front, target_speed=25)
    expected = hand_idm(v, v0, gap, v_front)
    assert idm.acceleration(v, v0, gap, v_front) == pytest.approx(expected, rel=1e-12)
    assert follower.acceleration(follower, leader) == pytest.approx(expected, rel=1e-12)


def mobil(cars, **kw) -> int:
    env = scene_env(cars, **{"rules": {"enabled": False}, **kw})
    return mobil_policy(env)({})


def test_mobil_changes_when_the_gain_exceeds_the_threshold():
    # Held up by a car 20 m ahead at 10 m/s: the empty right lane gains ~30 m/s^2.
    assert mobil([(20.0, 1, 10.0), (25.0, 0, 10.0)]) == RIGHT
    assert mobil([]) == KEEP  # free road: nothing to gain


def test_mobil_does_not_impose_hard_braking_on_the_new_follower():
    # A fast car 8 m behind in the right lane would brake at ~190 m/s^2; the left lane is worse
    # than staying (a slow car 15 m ahead).
    assert mobil([(20.0, 1, 10.0), (-8.0, 2, 25.0), (15.0, 0, 10.0)]) == KEEP
    # The same follower 60 m back brakes less than 2 m/s^2: the change is allowed.
    assert mobil([(20.0, 1, 10.0), (-60.0, 2, 20.0), (15.0, 0, 10.0)]) == RIGHT


def test_mobil_gain_is_own_acceleration_gain():
    # Left gains less than right (a car 40 m ahead there), so right is chosen.
    cars = [(20.0, 1, 10.0), (40.0, 0, 12.0)]
    target = 49.5 * 0.44704
    own = hand_idm(20.0, target, 20.0, 10.0)
    left = hand_idm(20.0, target, 40.0, 12.0)
    right = hand_idm(20.0, target, None, 0.0)
    assert right - own > left - own > 0.2
    assert mobil(cars) == RIGHT


# --------------------------------------------------------------------------- boundaries
# Each rule at the edge of its condition: the values on either side are worked out here.
TARGET = 49.5 * 0.44704  # the ego's target speed, m/s (22.128...)


def test_rules_only_look_ahead_is_56_m_exclusive():
    # A slow car exactly 56 m ahead (centre to centre) is beyond the look-ahead; 55.99 m holds
    # the ego up, and with both neighbouring lanes empty the left one (checked first) is taken.
    assert rules_only([(56.0, 1, 10.0)]) == KEEP
    assert rules_only([(55.99, 1, 10.0)]) == LEFT


def test_rules_only_is_held_up_only_by_a_car_slower_than_target_minus_half_a_metre_per_s():
    assert rules_only([(30.0, 1, TARGET - 0.5)]) == KEEP  # exactly 21.628 m/s: not slower
    assert rules_only([(30.0, 1, 21.6)]) == LEFT
    assert rules_only([(30.0, 1, 21.0)]) == LEFT  # 0.63 m/s under 21.628: held up


def test_rules_only_wants_strictly_more_free_road():
    # Both neighbouring lanes have a car as far ahead as the one holding the ego up: no lane is
    # freer, the ego stays. With both lanes empty (an equal, infinite gap) the left one wins,
    # the right one is not freer than it.
    assert rules_only([SLOW_AHEAD, (30.0, 0, 10.0), (30.0, 2, 10.0)]) == KEEP
    assert rules_only([SLOW_AHEAD]) == LEFT


def test_the_baselines_never_pick_the_lane_beyond_the_rightmost():
    # Held up in the rightmost lane (2 of 0..2) with a car in lane 1 too: lane 1 is still
    # freer (50 m > 30 m; MOBIL: 30 m ahead at 10 m/s beats 20 m), the empty "lane 3" is no
    # candidate.
    assert rules_only([(30.0, 2, 10.0), (50.0, 1, 10.0)], ego_lane=2) == LEFT
    assert mobil([(20.0, 2, 10.0), (30.0, 1, 10.0)], ego_lane=2) == LEFT


def test_mobil_changes_only_above_the_threshold_gain():
    # Ego at 20 m/s in the rightmost lane, a car 40 m ahead at 20 m/s; lane 1 has a car G ahead
    # at 20 m/s. No closing speed: s* = 10 + 1.5 * 20 = 40 m, and the free-road term is the same
    # in both lanes, so the gain is 3 (40/40)^2 - 3 (40/G)^2, 0.2 at G = 40 / sqrt(2.8 / 3).
    threshold_gap = 40.0 / math.sqrt(2.8 / 3.0)  # 41.404 m
    for gap, expected in ((threshold_gap - 0.05, KEEP), (threshold_gap + 0.05, LEFT)):
        gain = hand_idm(20.0, TARGET, gap, 20.0) - hand_idm(20.0, TARGET, 40.0, 20.0)
        assert (gain > 0.2) == (expected == LEFT)
        assert mobil([(40.0, 2, 20.0), (gap, 1, 20.0)], ego_lane=2) == expected


def test_mobil_takes_the_left_lane_on_equal_gains():
    # Held up in the middle lane with both neighbouring lanes empty: the same gain either way,
    # and the left lane (checked first) is kept unless the right one gains more.
    assert mobil([(20.0, 1, 10.0)]) == LEFT


def test_mobil_refusing_the_left_lane_still_considers_the_right():
    # A fast car 8 m behind in the left lane would brake at ~190 m/s^2: left is refused, the
    # empty right lane is taken.
    assert mobil([(20.0, 1, 10.0), (-8.0, 0, 25.0)]) == RIGHT


def test_mobil_braking_limit_is_2_m_s2_inclusive():
    # The new follower 49.5 m behind at 20 m/s, wanting 20 m/s (free-road term 0), behind the
    # ego at v: a = -3 (s*/49.5)^2, s* = 10 + 1.5 * 20 + 20 (20 - v) / (2 sqrt(15)). At the v
    # where s*/49.5 = sqrt(2/3) that is -2 m/s^2 exactly in floating point (highway-env's
    # IDMVehicle agrees below), not harder than the limit: the change is made. One ulp slower,
    # the follower would brake harder than 2 m/s^2: refused.
    v = 20.0 - (49.5 * math.sqrt(2.0 / 3.0) - 40.0) * 2.0 * math.sqrt(15.0) / 20.0  # 19.8387
    slower = float(np.nextafter(v, 0.0))
    network = RoadNetwork()
    network.add_lane("0", "1", StraightLane([0.0, 0.0], [1000.0, 0.0], speed_limit=30.0))
    road = Road(network=network, np_random=np.random.default_rng(0))
    lane = network.get_lane(("0", "1", 0))
    follower = IDMVehicle(road, lane.position(150.5, 0), speed=20.0, target_speed=20.0)
    for ego_speed, braking, expected in ((v, -2.0, RIGHT), (slower, -2.0000000000000018, KEEP)):
        ego = IDMVehicle(road, lane.position(200.0, 0), speed=ego_speed)
        assert follower.acceleration(follower, ego) == braking
        # held up in the left lane by a car 20 m ahead at 10 m/s, the right lane empty ahead
        cars = [(20.0, 0, 10.0), (-49.5, 1, 20.0)]
        assert mobil(cars, ego_lane=0, ego_speed=ego_speed) == expected


# --------------------------------------------------------------------------- politeness
# highway-env's MOBIL weighs the followers' accelerations by IDMVehicle.POLITENESS, which is 0 in
# the highway-env the lock pins: in the project's runs only the own gain and the braking limit
# decide. The baseline reads the constant (as highway-env's mobil does), so the followers' terms
# are pinned here with the constant set to 0.5, as a highway-env with that politeness would run.
POLITE_CARS = [(-40.0, 0, 20.0), (45.0, 1, 18.0), (-60.0, 1, 20.0)]  # old follower, new lane's


def polite_gain(old_front_gap: float, politeness: float) -> float:
    """MOBIL's gain of the ego (lane 0, 20 m/s) moving right among POLITE_CARS, with the old
    leader `old_front_gap` ahead at 15 m/s; each follower wants its own speed."""
    own_new = hand_idm(20.0, TARGET, 45.0, 18.0)
    own_old = hand_idm(20.0, TARGET, old_front_gap, 15.0)
    new_back_pred = hand_idm(20.0, 20.0, 60.0, 20.0)  # behind the ego
    new_back = hand_idm(20.0, 20.0, 60.0 + 45.0, 18.0)  # behind the new leader
    old_back = hand_idm(20.0, 20.0, 40.0, 20.0)  # behind the ego
    old_back_pred = hand_idm(20.0, 20.0, 40.0 + old_front_gap, 15.0)  # behind the old leader
    followers = new_back_pred - new_back + old_back_pred - old_back
    return own_new - own_old + politeness * followers


def highway_env_mobil(old_front_gap: float) -> bool:
    """highway-env's own IDMVehicle.mobil on the same scene, built on its own two-lane road."""
    network = RoadNetwork()
    for k in range(2):
        lane = StraightLane([0.0, 4.0 * k], [1000.0, 4.0 * k], width=4.0, speed_limit=40.0)
        network.add_lane("0", "1", lane)
    road = Road(network=network, np_random=np.random.default_rng(0))

    def car(dx, lane, v, target=None):
        position = network.get_lane(("0", "1", lane)).position(EGO_X + dx, 0.0)
        vehicle = IDMVehicle(road, position, speed=v, target_speed=v if target is None else target)
        road.vehicles.append(vehicle)
        return vehicle

    ego = car(0.0, 0, 20.0, TARGET)
    for dx, lane, v in [(old_front_gap, 0, 15.0), *POLITE_CARS]:
        car(dx, lane, v)
    return ego.mobil(("0", "1", 1))


def test_highway_envs_politeness_is_zero():
    assert IDMVehicle.POLITENESS == 0.0


def test_mobil_weighs_the_followers_by_highway_envs_politeness(monkeypatch):
    # The old leader's gap at which the polite gain is exactly the 0.2 threshold (the gain
    # falls with the gap: the ego is less held up), by bisection of the formula above: ~57.34 m.
    low, high = 50.0, 60.0
    assert polite_gain(low, 0.5) > 0.2 > polite_gain(high, 0.5)
    for _ in range(60):
        middle = (low + high) / 2
        low, high = (middle, high) if polite_gain(middle, 0.5) > 0.2 else (low, middle)
    monkeypatch.setattr(IDMVehicle, "POLITENESS", 0.5)
    for gap, expected in ((low - 0.01, RIGHT), (low + 0.01, KEEP)):
        assert highway_env_mobil(gap) == (expected == RIGHT)
        assert mobil([(gap, 0, 15.0), *POLITE_CARS], ego_lane=0) == expected
    # Impolite, the own gain alone (-2.02 - -1.56 m/s^2 at 57.3 m) is no reason to change.
    monkeypatch.setattr(IDMVehicle, "POLITENESS", 0.0)
    assert polite_gain(low - 0.01, 0.0) < 0.2 and not highway_env_mobil(low - 0.01)
    assert mobil([(low - 0.01, 0, 15.0), *POLITE_CARS], ego_lane=0) == KEEP
