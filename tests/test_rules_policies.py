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
