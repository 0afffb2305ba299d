"""The ego vehicle: highway-env's lane-change lateral control plus lcbench's speed rule.

The speed rule (`speed_command`): speed up at a fixed rate towards the target speed, never above
it; slow down at the same rate while the nearest car ahead, in the ego's lane or in the lane it
is changing into, is within the follow distance bumper to bumper and slower than the ego, or
closer than half that distance whatever its speed. It never holds a speed (it is always
accelerating or braking, clipped at the target and at 0) and acts at once, without the
published code's planning lag. This is lcbench's rule, not the published code's, whose rule
(docs/paper.md) looks at the target lane only, centre to centre, holds the speed behind a
faster car and acts through a 1 s planned path.

`speed_command` is compiled (numba, `lcbench.env.traffic_kernels.jit`), so the stock core's
`EgoVehicle` (one highway-env vehicle, calling it from Python) and the fast core's ego rows (its
kernels, calling it per row) compute it alike.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import numpy as np
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from lcbench.env.traffic import lane_band
from lcbench.env.traffic_kernels import jit, maximum, minimum

MPH = 0.44704
"""Metres per second in one mile per hour."""

LeaderFn = Callable[[float, int], "tuple[float, float] | None"]


@jit
def clip_command(command, speed, cruise, dt):
    """An acceleration that neither passes the target speed nor reverses, within one step."""
    upper = (cruise - speed) / dt
    lower = -speed / dt
    return minimum(maximum(command, lower), upper)


@jit
def speed_command(speed, gap, lead_speed, cruise, accel, follow, dt):
    """The rule's acceleration; `gap` is bumper to bumper to the car ahead (inf: none)."""
    slow_down = gap < follow and (lead_speed < speed or gap < 0.5 * follow)
    return clip_command(-accel if slow_down else accel, speed, cruise, dt)


@jit
def speed_commands(speed, gap, lead_speed, cruise, accel, follow, dt, active):
    """`speed_command` of K egos (arrays), 0 for those that wait (`active` False)."""
    out = np.zeros(len(speed))
    for k in range(len(speed)):
        if active[k]:
            out[k] = speed_command(
                speed[k], gap[k], lead_speed[k], cruise[k], accel[k], follow[k], dt
            )
    return out


@jit
def clip_commands(command, speed, cruise, dt, active):
    """`clip_command` of K egos (arrays), 0 for those that wait."""
    out = np.zeros(len(speed))
    for k in range(len(speed)):
        if active[k]:
            out[k] = clip_command(command[k], speed[k], cruise[k], dt)
    return out


def code_leader(ego_x, ego_speed, target, car_x, car_speed, car_lane, valid, follow, lag_s):
    """The published code's "car ahead" for each of K egos: a car of the target lane (only)
    within `follow` m ahead centre to centre, now or with both projected `lag_s` on at constant
    speed (the end of the planned path). Cars are (K, T) arrays, `valid` masks them. Returns
    (is there one (K,), the speed of the nearest one now (K,))."""
    if not car_x.shape[1]:
        return np.zeros(len(ego_x), dtype=bool), np.zeros(len(ego_x))
    follow = np.asarray(follow, dtype=float).reshape(-1, 1)  # one per ego, or one for all
    now = car_x - ego_x[:, None]
    later = (car_x + car_speed * lag_s) - (ego_x + ego_speed * lag_s)[:, None]
    close = ((now > 0) & (now < follow)) | ((later > 0) & (later < follow))
    inside = valid & (car_lane == target[:, None]) & close
    nearest = np.where(inside, now, np.inf).argmin(axis=1)
    return inside.any(axis=1), car_speed[np.arange(len(ego_x)), nearest]


def code_speed_command(speed, ahead, lead_speed, accel):
    """The published code's command: slower car ahead: brake; a car ahead not slower: hold;
    none: speed up (the target and 0 are the clip's, when the command is applied)."""
    return np.where(ahead, np.where(lead_speed < speed, -accel, 0.0), accel)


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
        rule: str = "lcbench",
        lag_s: float = 1.0,
        scene: Callable[[], object] | None = None,
    ):
        super().__init__(road, position, heading, speed, target_lane_index, cruise_speed)
        self.cruise_speed = cruise_speed
        self.accel_rate = acceleration
        self.follow_distance = follow_distance
        self.lane_width = lane_width
        self.lanes_count = lanes_count
        self.leader = leader
        self.dt = dt
        self.rule, self.lag_s, self.scene = rule, lag_s, scene
        # the original_code rule's planned path: commands act lag_steps steps after they are made
        self.lag_steps = round(lag_s / dt) if rule == "original_code" else 0
        self.planned = deque([0.0] * self.lag_steps)

    @classmethod
    def create_from(cls, vehicle) -> Vehicle:
        """A plain kinematic copy (highway-env's trajectory history uses it)."""
        return Vehicle.create_from(vehicle)

    @property
    def x(self) -> float:
        """position[0]: what the env reads every simulation step (a core whose state is
        arrays reads it without building the position array)."""
        return float(self.position[0])

    @property
    def y(self) -> float:
        """position[1], as `x`."""
        return float(self.position[1])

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
        if self.rule == "original_code":
            return self._code_command()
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

    def _code_command(self) -> float:
        snap = self.scene()
        ahead, lead = code_leader(
            np.array([float(self.position[0])]),
            np.array([float(self.speed)]),
            np.array([self.target_lane_index[2]]),
            snap.x[None, :],
            snap.speed[None, :],
            snap.lane[None, :],
            np.ones((1, len(snap.x)), dtype=bool),
            self.follow_distance,
            self.lag_s,
        )
        command = float(code_speed_command(self.speed, ahead[0], lead[0], self.accel_rate))
        if self.lag_steps:
            self.planned.append(command)
            command = self.planned.popleft()
        return float(clip_command(command, self.speed, self.cruise_speed, self.dt))

    def act(self, action=None) -> None:
        steering = self.steering_control(self.target_lane_index)
        steering = min(max(steering, -self.MAX_STEERING_ANGLE), self.MAX_STEERING_ANGLE)
        self.action = {"steering": steering, "acceleration": self.longitudinal_command()}
