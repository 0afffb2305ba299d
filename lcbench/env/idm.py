"""The Intelligent Driver Model with highway-env's `IDMVehicle` constants, once.

Written with numpy operations in the order highway-env computes them, so the same functions
serve the vectorised traffic core (arrays, bitwise highway-env's accelerations) and the MOBIL
baseline (scalars).
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

COMFORT_ACC_MAX = float(IDMVehicle.COMFORT_ACC_MAX)
COMFORT_ACC_MIN = float(IDMVehicle.COMFORT_ACC_MIN)
DISTANCE_WANTED = float(IDMVehicle.DISTANCE_WANTED)  # centre to centre: 5 m + a car length
TIME_WANTED = float(IDMVehicle.TIME_WANTED)
DELTA = float(IDMVehicle.DELTA)
SQRT_AB2 = 2 * np.sqrt(-IDMVehicle.COMFORT_ACC_MAX * IDMVehicle.COMFORT_ACC_MIN)
MIN_GAP = 1e-2  # highway-env's utils.not_zero for a positive gap or target speed


def free_road(speed_ratio, delta=DELTA):
    """Free-road term: a_max (1 - (v / v0)^delta), `speed_ratio` = max(v, 0) / max(v0, 0.01)."""
    return COMFORT_ACC_MAX * (1 - np.power(speed_ratio, delta))


def interaction(speed, closing_speed, gap):
    """Interaction term a_max (s* / s)^2, s* = d0 + v T + v dv / (2 sqrt(a b)), s > 0."""
    ratio = (DISTANCE_WANTED + speed * TIME_WANTED + speed * closing_speed / SQRT_AB2) / gap
    return COMFORT_ACC_MAX * (ratio * ratio)


def acceleration(speed: float, target_speed: float, gap: float | None, front_speed: float = 0.0):
    """IDMVehicle.acceleration of a follower on a straight lane, `gap` centre to centre
    (None: no car ahead)."""
    accel = free_road(max(speed, 0.0) / max(target_speed, MIN_GAP))
    if gap is not None:
        accel = accel - interaction(speed, speed - front_speed, max(gap, MIN_GAP))
    return float(accel)
