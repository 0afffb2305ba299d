"""The ego vehicle: highway-env's lane-change lateral control plus lcbench's speed rule.

The speed rule (`speed_command`): speed up at a fixed rate towards the target speed, never above
it; slow down at the same rate while the nearest car ahead, in the ego's lane or in the lane it
is changing into, is within the follow distance bumper to bumper and slower than the ego, or
closer than half that distance whatever its speed. It never holds a speed (it is always
accelerating or braking, clipped at the target and at 0) and acts at once, without the
published code's planning lag. This is lcbench's rule, not the published code's, whose rule
(docs/paper.md) looks at the target lane only, centre to centre, holds the speed behind a
faster car and acts through a 1 s planned path.

`speed_command` is written with numpy operations, so the stock core's `EgoVehicle` (one
highway-env vehicle) and the fast core's ego rows (arrays, `lcbench.env.fast_traffic`) compute
it alike.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from lcbench.env.traffic import lane_band

MPH = 0.44704
"""Metres per second in one mile per hour."""

LeaderFn = Callable[[float, int], "tuple[float, float] | None"]


def speed_command(speed, gap, lead_speed, cruise, accel, follow, dt):
    """The rule's acceleration; `gap` is bumper to bumper to the car ahead (inf: none)."""
    slow_down = (gap < follow) & ((lead_speed < speed) | (gap < 0.5 * follow))
    command = np.where(slow_down, -accel, accel)
    upper = (cruise - speed) / dt
    lower = -speed / dt
    return np.minimum(np.maximum(command, lower), upper)


class EgoVehicle(ControlledVehicle):
    """Keeps its lane or follows a commanded lane change; its speed follows `speed_command`."""

    def __init__(
        self,
        road,
        position,
        heading: float = 0.0,
        speed: float = 0.0,
        target_lane_index=None,
        *,
        cruise_speed: float,
        acceleration: float,
        follow_distance: float,
        lane_width: float,
        lanes_count: int,
        leader: LeaderFn,
        dt: float,
    ):
        super().__init__(road, position, heading, speed, target_lane_index, cruise_speed)
        self.cruise_speed = cruise_speed
        self.accel_rate = acceleration
        self.follow_distance = follow_distance
        self.lane_width = lane_width
        self.lanes_count = lanes_count
        self.leader = leader
        self.dt = dt

    @classmethod
    def create_from(cls, vehicle) -> Vehicle:
        """A plain kinematic copy (highway-env's trajectory history uses it)."""
        return Vehicle.create_from(vehicle)

    def band(self) -> int:
        """The lane band that holds the ego's centre (0 = leftmost)."""
        return lane_band(self.position[1], self.lane_width, self.lanes_count)

    def gap_ahead(self) -> tuple[float, float]:
        """Bumper-to-bumper gap and speed of the nearest car ahead in the ego's lanes (the lower
        lane on a tie); (inf, inf) when there is none."""
        x = float(self.position[0])
        best = None
        for lane in sorted({self.band(), self.target_lane_index[2]}):
            found = self.leader(x, lane)
            if found is not None and (best is None or found[0] < best[0]):
                best = found
        if best is None:
            return float("inf"), float("inf")
        return best[0] - self.LENGTH, best[1]

    def longitudinal_command(self) -> float:
        gap, lead_speed = self.gap_ahead()
        return float(
            speed_command(
                self.speed,
                gap,
                lead_speed,
                self.cruise_speed,
                self.accel_rate,
                self.follow_distance,
                self.dt,
            )
        )

    def act(self, action=None) -> None:
        steering = self.steering_control(self.target_lane_index)
        steering = min(max(steering, -self.MAX_STEERING_ANGLE), self.MAX_STEERING_ANGLE)
        self.action = {"steering": steering, "acceleration": self.longitudinal_command()}
