"""The ego vehicle: highway-env's lane-change lateral control plus the paper's speed rule."""

from __future__ import annotations

from collections.abc import Callable

from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from lcbench.env.traffic import lane_band

MPH = 0.44704
"""Metres per second in one mile per hour."""

LeaderFn = Callable[[float, int], "tuple[float, float] | None"]


class EgoVehicle(ControlledVehicle):
    """Keeps its lane or follows a commanded lane change; its speed is rule-based.

    The longitudinal rule is the original code's: speed up at a fixed rate to the target speed,
    and slow down at the same rate while a slower car is within the follow distance ahead in
    the ego's lane (or in the lane it is changing into). The speed never exceeds the target.
    """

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

    def gap_ahead(self) -> tuple[float, float] | None:
        """Bumper-to-bumper gap and speed of the nearest car ahead in the ego's lanes."""
        x = float(self.position[0])
        lanes = {self.band(), self.target_lane_index[2]}
        best = None
        for lane in lanes:
            found = self.leader(x, lane)
            if found is not None and (best is None or found[0] < best[0]):
                best = found
        if best is None:
            return None
        return best[0] - self.LENGTH, best[1]

    def longitudinal_command(self) -> float:
        ahead = self.gap_ahead()
        slow_down = False
        if ahead is not None:
            gap, lead_speed = ahead
            slow_down = gap < self.follow_distance and (
                lead_speed < self.speed or gap < 0.5 * self.follow_distance
            )
        if slow_down:
            command = -self.accel_rate
        else:
            command = self.accel_rate
        upper = (self.cruise_speed - self.speed) / self.dt
        lower = -self.speed / self.dt
        return min(max(command, lower), upper)

    def act(self, action=None) -> None:
        steering = self.steering_control(self.target_lane_index)
        steering = min(max(steering, -self.MAX_STEERING_ANGLE), self.MAX_STEERING_ANGLE)
        self.action = {"steering": steering, "acceleration": self.longitudinal_command()}
