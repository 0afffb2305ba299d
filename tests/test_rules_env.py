"""The paper's rules in the environment, each against an expectation worked out here.

Scenes are placed by hand (the ego and the cars at chosen gaps, lanes and speeds); speeds are
measured from the ego's own positions step by step, never read from the env's info.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import struct

import numpy as np
import pytest
from scenes import DT, KEEP, LEFT, MPH, RIGHT, make, scene, step

from lcbench.env import EnvConfig, LaneChangeEnv
from lcbench.env.lane_change_env import chain_collisions
from lcbench.env.reward import (
    INERT_WHILE_ZERO,
    DecisionOutcome,
    RewardParams,
    reward_params,
    reward_terms,
    same_rewards,
)


# --------------------------------------------------------------------------- decision timing
@pytest.mark.parametrize("interval, steps", [(1.0, 15), (0.6, 9), (2.0, 30)])
def test_a_straight_drive_lasts_the_minimum_interval(interval, steps):
    env = make(decision_min_interval_s=interval)
    rec, _, info = step(env, KEEP, ego_lane=1, ego_speed=20.0)
    assert len(rec.x) == steps
    assert info["period_s"] == pytest.approx(steps * DT)


def test_a_lane_change_lasts_until_the_ego_is_settled_in_the_target_lane():
    env = make()
    rec, _, info = step(env, RIGHT, ego_lane=1, ego_speed=20.0, cars=[(40.0, 1, 20.0)])
    off = [abs(y - 8.0) for y in rec.y]
    settled = [k for k in range(15, len(off) + 1) if off[k - 1] < 0.3]
    assert settled and len(rec.x) == settled[0]  # the first step >= 1 s within 0.3 m
    assert off[-2] >= 0.3 > off[-1]
    assert len(rec.x) > 15 and info["period_s"] == pytest.approx(len(rec.x) * DT)


def test_a_settle_offset_of_zero_hits_the_maximum_period():
    env = make(settle_offset_m=1e-9, max_decision_period_s=2.0)
    rec, _, info = step(env, RIGHT, ego_lane=1, ego_speed=20.0, cars=[(40.0, 1, 20.0)])
    assert len(rec.x) == 30 and info["period_s"] == pytest.approx(2.0)


def test_about_one_decision_per_second_over_a_lap():
    env = LaneChangeEnv(config={"lap_length_m": 3000.0})
    env.reset(seed=4)
    done, info, decisions = False, {}, 0
    while not done:
        _, _, terminated, truncated, info = env.step(KEEP)
        decisions += 1
        done = terminated or truncated
    # Every keep-lane period is 1 s except the last, cut short where the lap ends.
    assert decisions == math.ceil(info["time_s"] - 1e-9) == info["episode_decisions"]
    assert info["time_s"] > 100  # a real lap: the ego did not race through it

    env.reset(seed=4)
    rng = np.random.default_rng(0)
    done, decisions = False, 0
    while not done:
        _, _, terminated, truncated, info = env.step(int(rng.integers(3)))
        decisions += 1
        done = terminated or truncated
    assert 1.0 <= info["time_s"] / decisions < 1.3  # lane changes last a little longer


# --------------------------------------------------------------------------- the ego's speed rule
def test_the_ego_starts_slow_in_the_middle_lane():
    env = LaneChangeEnv(config={"lap_length_m": 400.0})
    obs, info = env.reset(seed=0)
    assert env.vehicle.speed == 5.0 and env.vehicle.position[1] == 4.0
    assert info["lane"] == 1 and info["distance_m"] == 0.0
    assert obs["ego"][0] == pytest.approx(5.0 / MPH / 50.0)


def test_the_ego_speeds_up_at_5_m_s2_on_an_empty_road():
    env = make()
    rec, _, _ = step(env, KEEP, ego_lane=1, ego_speed=15.0)
    np.testing.assert_allclose(rec.speed, 15.0 + 5.0 * DT * np.arange(1, 16), atol=1e-9)


def test_the_ego_holds_49_5_mph_and_never_exceeds_it():
    env = make()
    target = 49.5 * MPH
    rec, _, _ = step(env, KEEP, ego_lane=1, ego_speed=21.5)
    assert rec.speed[0] == pytest.approx(21.5 + 5.0 * DT)
    assert rec.speed[1] == pytest.approx(target, abs=1e-12)  # 21.83 + 0.33 would overshoot
    assert rec.speed[-1] == pytest.approx(target, abs=1e-12)
    assert max(rec.speed) <= target + 1e-12


@pytest.mark.parametrize(
    "centre_gap, lead_speed, brakes",
    [
        (24.0, 15.0, True),  # 19 m bumper to bumper, slower: brake
        (26.0, 15.0, False),  # 21 m: outside the follow distance
        (14.0, 25.0, True),  # 9 m, faster: under half the follow distance, brake anyway
        (16.0, 25.0, False),  # 11 m, faster: no reason to brake
    ],
)
def test_the_ego_slows_down_within_the_follow_distance(centre_gap, lead_speed, brakes):
    env = make()
    rec, _, _ = step(env, KEEP, ego_lane=1, ego_speed=20.0, cars=[(centre_gap, 1, lead_speed)])
    expected = 20.0 - 5.0 * DT if brakes else 20.0 + 5.0 * DT
    assert rec.speed[0] == pytest.approx(expected)


def test_the_ego_brakes_at_5_m_s2_behind_a_slow_car():
    env = make()
    rec, _, _ = step(env, KEEP, ego_lane=1, ego_speed=20.0, cars=[(21.0, 1, 12.0)])
    assert rec.speed[0] == pytest.approx(20.0 - 5.0 * DT)
    assert rec.speed[1] == pytest.approx(20.0 - 10.0 * DT)


def test_a_slow_car_in_the_target_lane_slows_the_ego_during_a_change():
    env = make()
    # The change is legal (a car ahead in the ego's lane), the target lane has a slow car
    # 20 m ahead (15 m bumper to bumper): the ego brakes from the first step.
    rec, _, info = step(
        env, RIGHT, ego_lane=1, ego_speed=20.0, cars=[(45.0, 1, 20.0), (20.0, 2, 10.0)]
    )
    assert info["lane_changed"]
    assert rec.speed[0] == pytest.approx(20.0 - 5.0 * DT)


# --------------------------------------------------------------------------- the rule filter
def test_the_envs_rule_filter_has_the_papers_settings():
    """docs/paper.md, "The rule filter": 100 points of 0.02 s (2 s), threshold 8 m, the ego
    reaching the target lane centre 30 m on; the published code's gap rule: 25 m ahead, 30 m
    behind. These are EnvConfig's defaults, and the filter the env builds is made of them."""
    rules = EnvConfig().rules
    assert (rules.enabled, rules.check) == (False, "trajectory")
    assert (rules.horizon_steps, rules.step_s, rules.threshold_m) == (100, 0.02, 8.0)
    assert (rules.gap_ahead_m, rules.gap_behind_m) == (25.0, 30.0)
    f = make(rules={"enabled": True}).rule_filter
    assert (f.horizon_steps, f.step_s, f.threshold_m, f.merge_distance_m) == (100, 0.02, 8.0, 30.0)
    f = make(rules={"horizon_steps": 90, "step_s": 0.015, "threshold_m": 7.5}).rule_filter
    assert (f.horizon_steps, f.step_s, f.threshold_m) == (90, 0.015, 7.5)  # read from the config


def filter_verdict(car: tuple[float, int, float], **rules) -> tuple[bool, bool]:
    """(rule_filter_allows, not info["rule_vetoed"]) for a change from the middle lane into the
    left one (d = 4 -> 0) of an ego at 20 m/s, with `car` (dx, lane 0, speed) in the target
    lane and a car 40 m ahead in the ego's lane (so the change is valid)."""
    env = make(rules={"enabled": True, **rules})
    placed = {"ego_lane": 1, "ego_speed": 20.0, "cars": [(40.0, 1, 20.0), car]}
    scene(env, **placed)
    allows = env.rule_filter_allows(0)
    _, _, info = step(env, LEFT, **placed)
    assert info["lane_changed"] == (not info["rule_vetoed"])
    return allows, not info["rule_vetoed"]


@pytest.mark.parametrize("gap, allowed", [(7.99, False), (8.01, True)])
def test_the_env_vetoes_a_change_closer_than_8_m(gap, allowed):
    # A car in the target lane at the ego's speed: the gap stays, and from t = 1.5 s (the ego
    # 30 m on, in the lane) the predicted distance is the gap itself.
    assert filter_verdict((gap, 0, 20.0)) == (allowed, allowed)
    assert filter_verdict((gap, 0, 20.0), threshold_m=gap - 0.05) == (True, True)  # configured


@pytest.mark.parametrize("gap, allowed", [(57.6, False), (58.4, True)])
def test_the_env_predicts_2_s_ahead(gap, allowed):
    # A car `gap` behind in the target lane, closing at 25 m/s: from t = 1.5 s the ego is in the
    # lane and the distance is gap - 25 t. At 2 s: 7.6 m (vetoed) / 8.4 m (allowed); a horizon
    # ending at 1.98 s (99 points, or 90, or 0.015 s steps) sees 8.1 m and over, so allows
    # both; one ending at 2.02 s (101 points) sees 7.9 m and vetoes both.
    assert filter_verdict((-gap, 0, 45.0)) == (allowed, allowed)
    end = 100 * 0.02
    assert (gap - 25.0 * end >= 8.0) == allowed
    assert gap - 25.0 * 1.98 > 8.0 and gap - 25.0 * 2.02 < 8.0


# --------------------------------------------------------------------------- reward
PAPER_REWARD = {
    "r_co": -10.0,
    "r_ch1": -5.0,
    "r_ch2": -3.0,
    "r_ch3": -1.0,
    "lambda_v": 0.04,
    "v_ref_mph": 25.0,
    "r_chain": 0.0,
    "penalize_illegal": True,
    "penalize_invalid": True,
    "charge_vetoed_requests": False,
}
VARIANTS = {
    "paper": {},
    "original_code": {"r_co": -20.0, "charge_vetoed_requests": True},
    "chain_collision": {"r_chain": -20.0},
    "no_lane_change_cost": {"r_ch3": 0.0},
    "speed_only": {"r_ch3": 0.0, "penalize_illegal": False, "penalize_invalid": False},
    "heavy_collision": {"r_co": -50.0},
}


def speed_term(p: dict, mph: float) -> float:
    return p["lambda_v"] * (mph - p["v_ref_mph"])


def test_the_speed_term_of_a_driven_period():
    # 15 -> 20 m/s over 15 steps of 1/15 s: the positions advance by the speed before each
    # step, so the mean speed is 15 + 5 * 7/15 = 17.333 m/s = 38.774 MPH.
    env = make()
    rec, reward, _ = step(env, KEEP, ego_lane=1, ego_speed=15.0)
    mph = (260.0 / 15.0) / MPH
    assert rec.mean_mph == pytest.approx(mph)
    assert reward == pytest.approx(0.04 * (mph - 25.0))  # 0.5509


def test_cruising_at_the_target_speed_earns_0_98():
    env = make()
    _, reward, _ = step(env, KEEP, ego_lane=1, ego_speed=49.5 * MPH)
    assert reward == pytest.approx(0.04 * (49.5 - 25.0))


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_reward_case_of_every_variant(variant):
    p = {**PAPER_REWARD, **VARIANTS[variant]}

    # Normal drive.
    env = make(reward=variant)
    rec, reward, _ = step(env, KEEP, ego_lane=1, ego_speed=15.0)
    assert reward == pytest.approx(speed_term(p, rec.mean_mph))

    # A collision: the car 12 m ahead barely moves and the ego does not brake.
    env = make(reward=variant, ego_follow_distance_m=0.0)
    _, reward, info = step(env, KEEP, ego_lane=1, ego_speed=22.0, cars=[(12.0, 1, 0.5)])
    assert info["collisions"] >= 1 and reward == pytest.approx(p["r_co"])

    # Illegal: left from the leftmost lane; the ego stays.
    env = make(reward=variant)
    rec, reward, info = step(env, LEFT, ego_lane=0, ego_speed=15.0, cars=[(40.0, 0, 15.0)])
    assert info["illegal_lane_change"] and not info["lane_changed"]
    expected = p["r_ch1"] if p["penalize_illegal"] else speed_term(p, rec.mean_mph)
    assert reward == pytest.approx(expected)

    # Invalid: a change with nothing ahead; it is still executed.
    env = make(reward=variant)
    rec, reward, info = step(env, RIGHT, ego_lane=1, ego_speed=15.0)
    assert info["invalid_lane_change"] and info["lane_changed"]
    expected = p["r_ch2"] if p["penalize_invalid"] else speed_term(p, rec.mean_mph) + p["r_ch3"]
    assert reward == pytest.approx(expected)

    # Legal lane change behind a car.
    env = make(reward=variant)
    rec, reward, info = step(env, RIGHT, ego_lane=1, ego_speed=15.0, cars=[(40.0, 1, 15.0)])
    assert info["lane_changed"] and not info["invalid_lane_change"]
    assert reward == pytest.approx(speed_term(p, rec.mean_mph) + p["r_ch3"])

    # A change the rule filter cancels (a car alongside in the target lane).
    env = make(reward=variant, rules={"enabled": True})
    cars = [(40.0, 1, 15.0), (2.0, 0, 15.0)]
    rec, reward, info = step(env, LEFT, ego_lane=1, ego_speed=15.0, cars=cars)
    assert info["rule_vetoed"] and not info["lane_changed"]
    charged = p["r_ch3"] if p["charge_vetoed_requests"] else 0.0
    assert reward == pytest.approx(speed_term(p, rec.mean_mph) + charged)


def test_a_chain_collision_costs_r_chain_per_collision():
    for variant, r_chain in (("chain_collision", -20.0), ("paper", 0.0)):
        env = make(reward=variant)
        cars = [(40.0, 1, 15.0), (-30.0, 2, 20.0), (-27.0, 2, 12.0)]  # two cars touching
        rec, reward, info = step(env, RIGHT, ego_lane=1, ego_speed=15.0, cars=cars)
        assert info["lane_changed"] and info["chain_collisions"] == 1
        assert reward == pytest.approx(speed_term(PAPER_REWARD, rec.mean_mph) - 1.0 + r_chain)


# Each per-episode count of INERT_WHILE_ZERO, as the period's outcome it sums (lane_change_env).
COUNT_OF_OUTCOME = {
    "collisions": lambda o: o.collisions,
    "illegal_requests": lambda o: int(o.illegal),
    "chain_collisions": lambda o: o.chain_collisions,
    "rule_vetoes": lambda o: int(o.vetoed),
}
OUTCOMES = [
    DecisionOutcome(speed, co, chain, *flags)
    for speed in (0.0, 12.5, 25.0, 49.5)
    for co in (0, 1, 2)
    for chain in (0, 1, 3)
    for flags in itertools.product((False, True), repeat=5)
]


def _reward_bits(params: RewardParams, outcome: DecisionOutcome) -> bytes:
    """The reward as the env sums it, as bits (so 0.0 and -0.0 differ)."""
    return struct.pack("<d", float(sum(reward_terms(params, outcome).values())))


def _changed(params: RewardParams, name: str) -> RewardParams:
    value = getattr(params, name)
    return dataclasses.replace(params, **{name: not value if isinstance(value, bool) else -37.5})


@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(RewardParams)])
def test_a_reward_field_is_inert_exactly_while_its_count_stays_zero(name):
    """What copying a run of another reward variant rests on (lcbench.stages.train): a field
    of INERT_WHILE_ZERO changes no period's reward, bit for bit, where its count is zero, and
    does change one where it is not; a field outside it changes one with every count zero."""
    base = RewardParams()
    other = _changed(base, name)
    differs = [o for o in OUTCOMES if _reward_bits(base, o) != _reward_bits(other, o)]
    if name in INERT_WHILE_ZERO:
        count = INERT_WHILE_ZERO[name]
        assert differs and all(COUNT_OF_OUTCOME[count](o) > 0 for o in differs)
        assert same_rewards(base, other, dict.fromkeys(COUNT_OF_OUTCOME, 0))
        assert not same_rewards(base, other, {**dict.fromkeys(COUNT_OF_OUTCOME, 0), count: 1})
    else:
        quiet = [o for o in differs if all(c(o) == 0 for c in COUNT_OF_OUTCOME.values())]
        assert quiet and not same_rewards(base, other, dict.fromkeys(COUNT_OF_OUTCOME, 0))


def test_same_rewards_takes_a_missing_count_as_nonzero():
    chain = reward_params("chain_collision")
    assert same_rewards(reward_params("paper"), chain, {"chain_collisions": 0})
    assert not same_rewards(reward_params("paper"), chain, {"collisions": 0})
    assert same_rewards(chain, reward_params("paper", {"r_chain": -20.0}), {})


def test_reward_overrides_are_applied():
    overrides = {"r_ch3": -2.5, "lambda_v": 0.1, "v_ref_mph": 30.0, "r_co": -7.0}
    env = make(reward_overrides=overrides)
    rec, reward, _ = step(env, RIGHT, ego_lane=1, ego_speed=15.0, cars=[(40.0, 1, 15.0)])
    assert reward == pytest.approx(0.1 * (rec.mean_mph - 30.0) - 2.5)
    env = make(reward_overrides=overrides, ego_follow_distance_m=0.0)
    _, reward, _ = step(env, KEEP, ego_lane=1, ego_speed=22.0, cars=[(12.0, 1, 0.5)])
    assert reward == pytest.approx(-7.0)
    env = make(reward_overrides={"penalize_invalid": False})
    rec, reward, _ = step(env, RIGHT, ego_lane=1, ego_speed=15.0)
    assert reward == pytest.approx(0.04 * (rec.mean_mph - 25.0) - 1.0)
    env = make(reward="speed_only", reward_overrides={"penalize_illegal": True, "r_ch1": -4.0})
    _, reward, _ = step(env, LEFT, ego_lane=0, ego_speed=15.0, cars=[(40.0, 0, 15.0)])
    assert reward == pytest.approx(-4.0)


@pytest.mark.parametrize(
    "variant, overrides, message",
    [
        (
            "nope",
            {},
            "reward: unknown variant 'nope'; allowed: paper, original_code, chain_collision, "
            "no_lane_change_cost, speed_only, heavy_collision",
        ),
        (
            "paper",
            {"r_c0": 1.0},
            "reward_overrides: unknown key 'r_c0'; allowed: charge_vetoed_requests, lambda_v, "
            "penalize_illegal, penalize_invalid, r_ch1, r_ch2, r_ch3, r_chain, r_co, v_ref_mph",
        ),
        (
            "paper",
            {"penalize_illegal": 1},
            "reward_overrides.penalize_illegal=1: expected true or false",
        ),
        ("paper", {"r_co": True}, "reward_overrides.r_co=True: expected a number"),
        ("paper", {"r_co": "-10"}, "reward_overrides.r_co='-10': expected a number"),
        ("paper", {"r_co": float("nan")}, "reward_overrides.r_co=nan: must be finite, |x| <= 1e6"),
        ("paper", {"r_co": 1_000_001.0}, "reward_overrides.r_co=1000001.0: must be finite"),
        ("paper", {"r_co": -1e6 - 1e-6}, "reward_overrides.r_co=-1000000.000001: must be finite"),
    ],
)
def test_a_bad_reward_override_is_one_line_naming_it(variant, overrides, message):
    with pytest.raises(ValueError) as caught:
        reward_params(variant, overrides)
    assert str(caught.value).startswith(message) and "\n" not in str(caught.value)


def test_reward_overrides_at_the_bounds_are_accepted():
    assert reward_params("paper", {"r_co": 1e6}).r_co == 1e6
    assert reward_params("paper", {"r_co": -1e6, "r_ch3": 0}).r_co == -1e6
    assert reward_params("paper", {"charge_vetoed_requests": True}).charge_vetoed_requests


# --------------------------------------------------------------------------- the invalid window
@pytest.mark.parametrize(
    "gap, invalid",
    [
        (54.0, False),  # rows 0..3 of the ego's column
        (58.0, False),  # rows -2..1: its rear still in rows 0..1
        (61.9, False),  # rows -3..0: the last gap that reaches row 0
        (62.5, True),  # rows -4..-1: off the grid, nothing ahead in rows 0..27
        (0.5, False),  # row 27..30: alongside, row 27 is ahead
        (-3.0, True),  # rows 28..31, behind the anchor: nothing ahead
    ],
)
def test_a_change_is_invalid_when_rows_0_to_27_of_the_ego_lane_are_empty(gap, invalid):
    env = make()
    _, _, info = step(env, RIGHT, ego_lane=1, ego_speed=15.0, cars=[(gap, 1, 15.0)])
    assert info["invalid_lane_change"] == invalid


def test_a_car_in_another_lane_does_not_make_a_change_valid():
    env = make()
    _, _, info = step(env, RIGHT, ego_lane=1, ego_speed=15.0, cars=[(30.0, 0, 15.0)])
    assert info["invalid_lane_change"]


# --------------------------------------------------------------------------- chain collisions
@pytest.mark.parametrize(
    "dx, since, expected",
    [
        (-100.0, 1.0, 1),
        (-100.5, 1.0, 0),
        (20.0, 1.0, 1),
        (20.5, 1.0, 0),
        (-50.0, 5.0, 1),
        (-50.0, 5.01, 0),
        (-50.0, math.inf, 0),  # no lane change yet this lap
    ],
)
def test_chain_collision_zone_and_window_boundaries(dx, since, expected):
    assert chain_collisions([500.0 + dx], 500.0, since, (-100.0, 20.0), 5.0) == expected


def test_chain_collisions_count_each_colliding_pair():
    xs = [400.0, 450.0, 600.0, 530.0]  # dx = -100, -50, +100, +30 from 500
    assert chain_collisions(xs, 500.0, 0.5, (-100.0, 20.0), 5.0) == 2


def test_the_env_counts_a_chain_collision_only_after_its_own_lane_change():
    env = make()
    cars = [(40.0, 1, 15.0), (-30.0, 2, 20.0), (-27.0, 2, 12.0)]
    _, _, info = step(env, KEEP, ego_lane=1, ego_speed=15.0, cars=cars)
    assert info["chain_collisions"] == 0
    env = make(chain_window_s=0.0)
    _, _, info = step(env, RIGHT, ego_lane=1, ego_speed=15.0, cars=cars)
    assert info["lane_changed"] and info["chain_collisions"] == 0  # the crash comes after 0 s


# --------------------------------------------------------------------------- traffic
@pytest.mark.parametrize(
    "density, window, count",
    [(10.0, [-150.0, 350.0], 15), (20.0, [-150.0, 350.0], 30), (10.0, [-100.0, 300.0], 12)],
)
def test_density_is_vehicles_per_km_per_lane_in_the_window(density, window, count):
    env = make(traffic_density=density, traffic_window_m=window)
    assert env.traffic.params.vehicles_count == count
    assert len(env.traffic.snapshot().x) == count


@pytest.mark.parametrize("core", ["fast", "highway_env"])
def test_traffic_stays_in_the_window_with_desired_speeds_in_range(core):
    env = LaneChangeEnv(config={"lap_length_m": 1500.0, "traffic_core": core})
    env.reset(seed=2)
    rng = np.random.default_rng(1)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(int(rng.integers(3)))
        done = terminated or truncated
        x = env.traffic.snapshot().x - env.vehicle.position[0]
        assert np.all((x >= -150.0) & (x <= 350.0))
    if core == "fast":
        desired = env.traffic.core.tv[env.traffic.core.lap_rows(0)]
    else:
        desired = np.array([v.target_speed for v in env.traffic.traffic])
    assert np.all((desired >= 13.0) & (desired <= 21.0))
    assert desired.std() > 0.5  # drawn, not one value


def desired_speeds(core: str, seeds=range(6), **config) -> np.ndarray:
    """The desired speeds drawn at reset for dense traffic (up to 90 cars), over six laps."""
    env = LaneChangeEnv(config={"lap_length_m": 400.0, "traffic_density": 60.0, **config})
    out = []
    for seed in seeds:
        env.reset(seed=seed)
        if core == "fast":
            out.append(env.traffic.core.tv[env.traffic.core.lap_rows(0)])
        else:
            out.append([v.target_speed for v in env.traffic.traffic])
    env.close()
    return np.concatenate(out)


@pytest.mark.parametrize("core", ["fast", "highway_env"])
def test_desired_speeds_are_uniform_over_13_to_21_m_s(core):
    """docs/contracts.md: traffic_speed_range [13, 21], desired speeds uniform over it. Some 450
    draws of U(13, 21) come within 0.1 m/s of either end (each misses with p < 1%), so a
    range narrowed or shifted by 0.1 m/s fails; a wider one puts draws outside it."""
    assert EnvConfig().traffic_speed_range == [13.0, 21.0]
    desired = desired_speeds(core, traffic_core=core)
    assert len(desired) > 400
    assert 13.0 <= desired.min() < 13.1 and 20.9 < desired.max() <= 21.0
    # uniform: each of the range's quarters holds about a quarter of the draws
    counts = np.histogram(desired, bins=4, range=(13.0, 21.0))[0]
    assert np.all(np.abs(counts / len(desired) - 0.25) < 0.06), counts
    narrow = desired_speeds(core, seeds=[0], traffic_core=core, traffic_speed_range=[16.0, 16.5])
    assert 16.0 <= narrow.min() < narrow.max() <= 16.5  # the env draws from the configured range
