"""The rule-based constraint: cancel a lane change whose predicted trajectory comes too close.

As in the original code, the ego is predicted along a path from its position to the target
lane centre, reached 30 m further on (a cubic with zero slope at both ends, which is what the
code's spline through the points at s, s+30 and s+60 m amounts to), at its present speed; the
cars in the target lane keep their speed and lane. If the Euclidean distance in (s, d) between
the ego and any of them falls under the threshold at any of the horizon's points, the change is
unsafe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RuleFilter:
    horizon_steps: int = 100
    step_s: float = 0.02
    threshold_m: float = 8.0
    merge_distance_m: float = 30.0

    def __post_init__(self):
        if self.horizon_steps < 1:
            raise ValueError(f"rules.horizon_steps: must be >= 1, got {self.horizon_steps}")
        if self.step_s <= 0:
            raise ValueError(f"rules.step_s: must be > 0, got {self.step_s}")
        if self.threshold_m < 0:
            raise ValueError(f"rules.threshold_m: must be >= 0, got {self.threshold_m}")

    @property
    def times(self) -> np.ndarray:
        return self.step_s * np.arange(1, self.horizon_steps + 1)

    def ego_path(
        self, s: float, d: float, speed: float, target_d: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Predicted (s, d) of the ego at each horizon point while it moves to target_d."""
        ego_s = s + speed * self.times
        u = np.clip((ego_s - s) / self.merge_distance_m, 0.0, 1.0)
        ego_d = d + (target_d - d) * (3 * u**2 - 2 * u**3)
        return ego_s, ego_d

    def min_distance(
        self,
        s: float,
        d: float,
        speed: float,
        target_d: float,
        cars_s: np.ndarray,
        cars_d: np.ndarray,
        cars_speed: np.ndarray,
    ) -> float:
        """Smallest predicted ego-car distance over the horizon (inf when no car is given)."""
        # The dtypes: integer inputs give the same floats (every one meets a float array in the
        # arithmetic below), so mutating them gives equivalent mutants.
        cars_s = np.asarray(cars_s, dtype=float)  # pragma: no mutate
        if cars_s.size == 0:
            return math.inf
        ego_s, ego_d = self.ego_path(s, d, speed, target_d)
        speeds = np.asarray(cars_speed, dtype=float)  # pragma: no mutate
        car_s = cars_s[:, None] + speeds[:, None] * self.times
        car_d = np.asarray(cars_d, dtype=float)[:, None]  # pragma: no mutate
        distance = np.hypot(car_s - ego_s[None, :], car_d - ego_d[None, :])
        return float(distance.min())

    def is_safe(self, s, d, speed, target_d, cars_s, cars_d, cars_speed) -> bool:
        return self.min_distance(s, d, speed, target_d, cars_s, cars_d, cars_speed) >= (
            self.threshold_m
        )
