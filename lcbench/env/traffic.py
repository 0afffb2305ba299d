"""Traffic around the ego: the interface every traffic core implements, and the stock core.

The environment talks to traffic only through `TrafficCore`, so the observation, the reward and
the rule filter never depend on how traffic is simulated. `HighwayEnvTraffic` is the reference:
highway-env's own `IDMVehicle` objects stepped by highway-env's `Road`. A faster core
(`lcbench.env.fast_traffic`) reproduces it with arrays.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle


@dataclass(frozen=True)
class TrafficParams:
    """What a traffic core needs to know from the environment config."""

    lanes_count: int
    lane_width: float
    vehicles_count: int
    window: tuple[float, float]
    speed_range: tuple[float, float]
    start_clearance: tuple[float, float] = (-80.0, 30.0)
    spawn_band_m: float = 30.0
    min_spawn_gap_m: float = 12.0
    # the published code's world, as options (EnvConfig documents them; the fast core has them)
    traffic_sees_ego: bool = True
    struck_cars_stay: bool = False
    collision_shape: str = "polygon"


@dataclass
class TrafficSnapshot:
    """Traffic vehicles (never the ego) as arrays, for the observation, filter and metrics."""

    x: np.ndarray
    y: np.ndarray
    speed: np.ndarray
    lane: np.ndarray
    length: np.ndarray


@dataclass
class StepEvents:
    """Collisions found in one simulation step, after the involved vehicles were removed."""

    ego_collisions: int = 0
    traffic_collision_x: list[float] = field(default_factory=list)
    """One entry per colliding pair of traffic vehicles: the pair's mean x."""


def lane_band(y: float, lane_width: float, lanes_count: int) -> int:
    """The lane band that holds a lateral position (lane 0 is centred on y = 0)."""
    return min(max(math.floor(y / lane_width + 0.5), 0), lanes_count - 1)


def lane_of(y: np.ndarray, lane_width: float, lanes_count: int) -> np.ndarray:
    """`lane_band` of many positions at once."""
    band = np.floor(np.asarray(y) / lane_width + 0.5)
    return np.minimum(np.maximum(band, 0), lanes_count - 1).astype(int)


class TrafficCore(ABC):
    """Simulates the traffic vehicles and steps the ego with them.

    A core owns the traffic vehicles, keeps `params.vehicles_count` of them inside the window
    around the ego for the whole lap (recycling those that leave it), resolves collisions by
    removing the traffic vehicles involved (or, with `struck_cars_stay`, leaving them on the
    road as wrecks that brake to a stop), and reports them.
    """

    def __init__(self, road: Road, params: TrafficParams, rng: np.random.Generator):
        self.road = road
        self.params = params
        self.rng = rng
        self.ego: Vehicle | None = None
        self._forget_contacts()

    def _forget_contacts(self) -> None:
        self._ego_contacts: set = set()
        self._pair_contacts: set = set()

    def _events(self, ego_crashed: bool, ego_hits: set, pairs: dict) -> StepEvents:
        """A step's collisions: `ego_hits` the vehicles touching the ego, `pairs` the touching
        traffic pairs (key: the pair, value: its mean x).

        Removed vehicles cannot touch twice; with `struck_cars_stay` a contact lasting several
        steps is one collision, so only contacts that did not exist at the step before count.
        """
        if not self.params.struck_cars_stay:
            ego = max(len(ego_hits), 1) if ego_crashed else 0
            return StepEvents(ego_collisions=ego, traffic_collision_x=list(pairs.values()))
        ego = 0
        if ego_crashed:
            ego = len(ego_hits - self._ego_contacts) if ego_hits else int(not self._ego_contacts)
        fresh = [x for pair, x in pairs.items() if pair not in self._pair_contacts]
        self._ego_contacts, self._pair_contacts = set(ego_hits), set(pairs)
        return StepEvents(ego_collisions=ego, traffic_collision_x=fresh)

    @abstractmethod
    def populate(self, ego: Vehicle) -> None:
        """Place the initial traffic around the ego (which is already on the road)."""

    @abstractmethod
    def step(self, dt: float) -> StepEvents:
        """Decide and integrate one step for every vehicle, the ego included, then resolve."""

    @abstractmethod
    def snapshot(self) -> TrafficSnapshot:
        """The traffic vehicles' present state."""

    @abstractmethod
    def leader(self, x: float, lane: int) -> tuple[float, float] | None:
        """Centre-to-centre distance and speed of the nearest traffic vehicle ahead of x in lane."""

    def make_ego(self, lane_index, x: float, speed: float, **rule):
        """The ego at x in its lane (`EgoVehicle`'s speed-rule keywords in `rule`)."""
        from lcbench.env.ego import EgoVehicle

        position = self.road.network.get_lane(lane_index).position(x, 0.0)
        return EgoVehicle(
            self.road,
            position,
            speed=speed,
            target_lane_index=lane_index,
            scene=self.snapshot,
            **rule,
        )

    def follower(self, x: float, lane: int) -> tuple[float, float] | None:
        """Centre-to-centre distance and speed of the nearest traffic vehicle behind x in lane."""
        snap = self.snapshot()
        behind = (snap.lane == lane) & (snap.x < x)
        if not behind.any():
            return None
        i = np.argmax(np.where(behind, snap.x, -np.inf))
        return float(x - snap.x[i]), float(snap.speed[i])

    def place(self, vehicles: list[tuple[float, int, float, float]]) -> None:
        """Replace the traffic by vehicles given as (x, lane, speed, desired speed), for scenes."""
        raise NotImplementedError

    def sync_render(self) -> None:
        """Bring `road.vehicles` up to date before highway-env draws it."""
        return None

    def _initial_slots(self, ego_x: float) -> list[tuple[float, int, float]]:
        """(x, lane, desired speed) of the initial traffic: uniform in the window, spaced."""
        p = self.params
        lo, hi = ego_x + p.window[0], ego_x + p.window[1]
        clear = (ego_x + p.start_clearance[0], ego_x + p.start_clearance[1])
        slots: list[tuple[float, int, float]] = []
        placed: list[list[float]] = [[] for _ in range(p.lanes_count)]
        attempts = 0
        while len(slots) < p.vehicles_count and attempts < 200 * max(p.vehicles_count, 1):
            attempts += 1
            x = float(self.rng.uniform(lo, hi))
            lane = int(self.rng.integers(p.lanes_count))
            if clear[0] < x < clear[1]:
                continue
            if any(abs(x - other) < p.min_spawn_gap_m for other in placed[lane]):
                continue
            placed[lane].append(x)
            slots.append((x, lane, float(self.rng.uniform(*p.speed_range))))
        return slots

    def _respawn_slot(self, ego_x: float, ahead: bool) -> tuple[float, int] | None:
        """A free (x, lane) at the far end of the window, or None if every lane is full there."""
        p = self.params
        snap = self.snapshot()
        edge = ego_x + (p.window[1] if ahead else p.window[0])
        for lane in self.rng.permutation(p.lanes_count):
            offset = float(self.rng.uniform(0.0, p.spawn_band_m))
            x = edge - offset if ahead else edge + offset
            in_lane = snap.lane == lane
            if np.all(np.abs(snap.x[in_lane] - x) >= p.min_spawn_gap_m):
                return x, int(lane)
        return None


class HighwayEnvTraffic(TrafficCore):
    """The reference core: highway-env `IDMVehicle`s on the `Road`, stepped by highway-env."""

    def populate(self, ego: Vehicle) -> None:
        self.ego = ego
        self._missing = 0
        self._forget_contacts()
        self.road.vehicles = [ego]
        for x, lane, desired in self._initial_slots(ego.position[0]):
            initial = desired if x > ego.position[0] else min(desired, 0.5 * desired + ego.speed)
            self.road.vehicles.append(self._make_vehicle(x, lane, initial, desired))

    def _make_vehicle(self, x: float, lane: int, speed: float, desired: float) -> IDMVehicle:
        lane_index = ("0", "1", lane)
        vehicle = IDMVehicle(
            self.road,
            self.road.network.get_lane(lane_index).position(x, 0.0),
            heading=0.0,
            speed=speed,
            target_lane_index=lane_index,
            target_speed=desired,
        )
        vehicle.timer = float(self.rng.uniform(0.0, IDMVehicle.LANE_CHANGE_DELAY))
        return vehicle

    def place(self, vehicles: list[tuple[float, int, float, float]]) -> None:
        self._forget_contacts()
        self.road.vehicles = [self.ego] + [
            self._make_vehicle(x, lane, speed, desired) for x, lane, speed, desired in vehicles
        ]

    @property
    def traffic(self) -> list[Vehicle]:
        return [v for v in self.road.vehicles if v is not self.ego]

    def step(self, dt: float) -> StepEvents:
        self.road.act()
        self.road.step(dt)
        crashed = [v for v in self.traffic if v.crashed]
        ego_crashed, hits = self.ego.crashed, []
        if ego_crashed:
            hits = [v for v in crashed if self._touching(v, self.ego)]
            self.ego.crashed = False
            self.ego.impact = None
        others = [v for v in crashed if v not in hits]
        pairs = {
            (a, b): float(a.position[0] + b.position[0]) / 2
            for i, a in enumerate(others)
            for b in others[i + 1 :]
            if self._touching(a, b)
        }
        events = self._events(ego_crashed, set(hits), pairs)
        if not self.params.struck_cars_stay:  # else highway-env brakes a crashed car to a stop
            for vehicle in crashed:
                self._recycle(vehicle, ahead=vehicle.position[0] < self.ego.position[0])
        self._recycle_out_of_window()
        return events

    def _touching(self, a: Vehicle, b: Vehicle) -> bool:
        gap = np.linalg.norm(a.position - b.position)
        return bool(gap <= (a.diagonal + b.diagonal) / 2 + 1.0)

    def _recycle_out_of_window(self) -> None:
        while self._missing and self._spawn(ahead=bool(self.rng.integers(2))):
            self._missing -= 1
        ego_x = self.ego.position[0]
        lo, hi = ego_x + self.params.window[0], ego_x + self.params.window[1]
        for vehicle in self.traffic:
            x = vehicle.position[0]
            if x < lo:
                self._recycle(vehicle, ahead=True)
            elif x > hi:
                self._recycle(vehicle, ahead=False)

    def _recycle(self, vehicle: Vehicle, ahead: bool) -> None:
        """Move a vehicle to the other end of the window, or drop it if there is no room now."""
        self.road.vehicles.remove(vehicle)
        if not self._spawn(ahead):
            self._missing += 1

    def _spawn(self, ahead: bool) -> bool:
        slot = self._respawn_slot(self.ego.position[0], ahead)
        if slot is None:
            return False
        x, lane = slot
        desired = float(self.rng.uniform(*self.params.speed_range))
        self.road.vehicles.append(self._make_vehicle(x, lane, desired, desired))
        return True

    def snapshot(self) -> TrafficSnapshot:
        traffic = self.traffic
        y = np.array([v.position[1] for v in traffic], dtype=float)
        return TrafficSnapshot(
            x=np.array([v.position[0] for v in traffic], dtype=float),
            y=y,
            speed=np.array([v.speed for v in traffic], dtype=float),
            lane=lane_of(y, self.params.lane_width, self.params.lanes_count),
            length=np.array([v.LENGTH for v in traffic], dtype=float),
        )

    def leader(self, x: float, lane: int) -> tuple[float, float] | None:
        best = None
        for v in self.traffic:
            if lane_band(v.position[1], self.params.lane_width, self.params.lanes_count) != lane:
                continue
            dx = v.position[0] - x
            if dx > 0 and (best is None or dx < best[0]):
                best = (float(dx), float(v.speed))
        return best
