"""The rule filter on its own, against arithmetic written out here (docs/paper.md's rule).

The ego is predicted along a path from its lateral position to the target lane's centre, reached
30 m further on (smooth: zero slope at both ends), at its present speed; the cars of the target
lane keep their speed and lane; 100 points of 0.02 s; a change is unsafe when any point comes
closer than 8 m (Euclidean in (s, d)).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lcbench.safety import RuleFilter

THRESHOLD_M, HORIZON, STEP_S, MERGE_M = 8.0, 100, 0.02, 30.0


def hand_ego_path(s: float, d: float, speed: float, target_d: float, t: float):
    u = min(speed * t / MERGE_M, 1.0)
    return s + speed * t, d + (target_d - d) * (3 * u * u - 2 * u * u * u)


def hand_min_distance(s, d, speed, target_d, car_s, car_d, car_speed):
    """(smallest distance, time of it) over the horizon, one point at a time."""
    best = (math.inf, None)
    for k in range(1, HORIZON + 1):
        t = k * STEP_S
        ego_s, ego_d = hand_ego_path(s, d, speed, target_d, t)
        gap = math.hypot(car_s + car_speed * t - ego_s, car_d - ego_d)
        best = min(best, (gap, t))
    return best


def verdict(car_s: float, car_speed: float, ego_speed: float = 20.0) -> bool:
    """is_safe for a change from the middle lane (d = 4) into the left one (d = 0)."""
    return RuleFilter().is_safe(0.0, 4.0, ego_speed, 0.0, [car_s], [0.0], [car_speed])


def test_the_paper_parameters_are_the_defaults():
    f = RuleFilter()
    assert (f.horizon_steps, f.step_s, f.threshold_m, f.merge_distance_m) == (100, 0.02, 8.0, 30.0)
    np.testing.assert_allclose(f.times[[0, 49, -1]], [0.02, 1.0, 2.0])


@pytest.mark.parametrize("t", [0.02, 0.5, 0.74, 1.0, 1.5, 2.0])
@pytest.mark.parametrize("speed", [5.0, 20.0, 30.0])
def test_predicted_ego_path_moves_sideways_to_the_target_lane(t, speed):
    ego_s, ego_d = RuleFilter().ego_path(10.0, 4.0, speed, 0.0)
    k = round(t / STEP_S) - 1
    expected_s, expected_d = hand_ego_path(10.0, 4.0, speed, 0.0, t)
    assert ego_s[k] == pytest.approx(expected_s, abs=1e-9)
    assert ego_d[k] == pytest.approx(expected_d, abs=1e-9)


def test_path_reaches_the_lane_centre_30_m_on_and_stays():
    ego_s, ego_d = RuleFilter().ego_path(0.0, 4.0, 20.0, 0.0)
    assert ego_d[0] == pytest.approx(4.0 - 4.0 * (3 * (0.4 / 30) ** 2 - 2 * (0.4 / 30) ** 3))
    assert ego_d[49] == pytest.approx(4.0 * (1 - (3 * (2 / 3) ** 2 - 2 * (2 / 3) ** 3)))  # 1.037
    after = ego_s >= 30.0
    assert after.sum() == 26 and np.all(ego_d[after] == 0.0)  # from t = 1.5 s on


def test_threshold_at_the_end_of_the_horizon():
    # Same speed as the ego in the target lane: the gap stays, and the ego is in that lane
    # from t = 1.5 s to the end, where the distance is the gap itself.
    assert hand_min_distance(0, 4, 20, 0, 7.9, 0, 20) == pytest.approx((7.9, 1.5))
    assert not verdict(7.9, 20.0)
    assert verdict(8.1, 20.0)


def test_threshold_at_the_start_of_the_horizon():
    # Pulling away at +20 m/s: closest at the first point (t = 0.02 s), where the ego has
    # moved 0.4 m and barely sideways: sqrt((g + 0.4)^2 + 3.9979^2) = 8 at g = 6.529.
    distance, when = hand_min_distance(0, 4, 20, 0, 6.50, 0, 40)
    assert when == pytest.approx(0.02) and distance < THRESHOLD_M
    assert not verdict(6.50, 40.0)
    distance, when = hand_min_distance(0, 4, 20, 0, 6.56, 0, 40)
    assert when == pytest.approx(0.02) and distance > THRESHOLD_M
    assert verdict(6.56, 40.0)
    # A horizon that started at t = 0 would see sqrt(6.56^2 + 4^2) = 7.68 and veto it.


def test_threshold_in_the_middle_of_the_horizon():
    # Ego at 30 m/s reaches the lane at t = 1 s; a car 7.55 / 7.65 m ahead pulls away at
    # +0.5 m/s: the closest approach is at t = 0.72 s, 7.947 m / 8.046 m.
    for gap, safe in ((7.55, False), (7.65, True)):
        distance, when = hand_min_distance(0, 4, 30, 0, gap, 0, 30.5)
        assert 0.5 < when < 1.0 and (distance >= THRESHOLD_M) == safe
        assert verdict(gap, 30.5, ego_speed=30.0) == safe
        assert RuleFilter().min_distance(0, 4, 30, 0, [gap], [0], [30.5]) == pytest.approx(distance)


def test_a_car_only_a_sideways_prediction_meets():
    # 7.5 m ahead at the same speed: 8.5 m away for an ego that stays in its lane, 7.5 m for
    # one that moves over.
    assert math.hypot(7.5, 4.0) > THRESHOLD_M
    assert not verdict(7.5, 20.0)


def test_cars_keep_their_speed_in_the_prediction():
    # 40 m behind, closing at 25 m/s: alongside at t = 1.6 s, so unsafe; at the ego's speed,
    # 40 m behind for the whole horizon: safe.
    assert not verdict(-40.0, 45.0)
    assert verdict(-40.0, 20.0)


def test_min_distance_over_several_cars_is_the_closest_one():
    cars_s, cars_d, cars_v = [30.0, -12.0, 9.0], [0.0, 0.2, -0.1], [18.0, 26.0, 21.0]
    expected = min(
        hand_min_distance(0, 4, 20, 0, s, d, v)[0]
        for s, d, v in zip(cars_s, cars_d, cars_v, strict=True)
    )
    got = RuleFilter().min_distance(0, 4, 20, 0, cars_s, cars_d, cars_v)
    assert got == pytest.approx(expected, abs=1e-9)


def test_no_car_in_the_target_lane_is_safe():
    assert RuleFilter().min_distance(0, 4, 20, 0, [], [], []) == math.inf
    assert RuleFilter().is_safe(0, 4, 20, 0, [], [], [])


@pytest.mark.parametrize("kwargs", [{"horizon_steps": 0}, {"step_s": 0.0}, {"threshold_m": -1.0}])
def test_bad_parameters_are_refused(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        RuleFilter(**kwargs)


def test_a_distance_of_exactly_the_threshold_is_safe():
    # Ego at s = 100 m and 20 m/s moving over from d = 4 to d = 0, a car at 108 m in the target
    # lane at 20 m/s: the gap stays 8 m, and from t = 1.5 s (the ego in the lane) the distance is
    # the gap itself, 8 m exactly (108 + 20 t - (100 + 20 t) is exact in floating point here).
    # The veto is for "closer than" the threshold: safe. 1 cm closer: unsafe.
    f = RuleFilter()
    assert f.min_distance(100.0, 4.0, 20.0, 0.0, [108.0], [0.0], [20.0]) == 8.0
    assert f.is_safe(100.0, 4.0, 20.0, 0.0, [108.0], [0.0], [20.0])
    assert not f.is_safe(100.0, 4.0, 20.0, 0.0, [107.99], [0.0], [20.0])


def test_the_smallest_allowed_parameters():
    # One horizon point (t = 0.02 s): the car 5 m ahead at the ego's speed, the ego 0.4 m on and
    # 4 (3 u^2 - 2 u^3) = 0.0021 m over (u = 0.4 / 30): 5 m along, 4 - 0.0021 m across.
    one = RuleFilter(horizon_steps=1)
    u = 0.4 / 30.0
    expected = math.hypot(5.0, 4.0 - 4.0 * (3 * u**2 - 2 * u**3))  # 6.4018
    np.testing.assert_allclose(one.times, [0.02])
    assert one.min_distance(0, 4, 20, 0, [5.0], [0.0], [20.0]) == pytest.approx(expected)
    # A zero threshold vetoes nothing (a distance is never negative), even a car at the same spot;
    # thresholds under 1 m are allowed.
    assert RuleFilter(threshold_m=0.0).is_safe(0, 0, 20, 0, [0.0], [0.0], [20.0])
    assert RuleFilter(threshold_m=0.5).is_safe(0, 0, 20, 0, [0.6], [0.0], [20.0])
    assert not RuleFilter(threshold_m=0.5).is_safe(0, 0, 20, 0, [0.4], [0.0], [20.0])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"horizon_steps": 0}, "rules.horizon_steps: must be >= 1, got 0"),
        ({"step_s": 0.0}, "rules.step_s: must be > 0, got 0.0"),
        ({"threshold_m": -1.0}, "rules.threshold_m: must be >= 0, got -1.0"),
    ],
)
def test_bad_parameters_are_refused_with_their_message(kwargs, message):
    with pytest.raises(ValueError) as refused:
        RuleFilter(**kwargs)
    assert str(refused.value) == message
