"""A vectorised traffic core: highway-env's IDM/MOBIL vehicles and the ego as numpy arrays, for
one lap or K laps at once.

`HighwayEnvTraffic` steps one Python `IDMVehicle` object per car, and `Road.neighbour_vehicles`
scans every car for every car, so a lap costs tens of seconds. `FastLaps` keeps the vehicles of
K laps as rows of one set of arrays and reproduces, operation for operation, what highway-env
does on a straight multi-lane road, for all laps in the same numpy calls:

- `IDMVehicle.act`: MOBIL `change_lane_policy` (timer, side lanes, the abort rule, politeness,
  minimum gain, maximum imposed braking), `ControlledVehicle.steering_control`, IDM
  `acceleration` / `desired_gap` (projected), the min over current and target lane during a
  change, the ACC_MAX clip;
- the ego's `EgoVehicle.act`: the same steering control towards its commanded lane, and
  `lcbench.env.ego.speed_command` behind its nearest leader;
- `Vehicle.step`: the kinematic bicycle model, the MAX_SPEED clip, collision impacts, the
  closest-lane update; `IDMVehicle.step`'s timer;
- `Road.step`'s collisions: the same circle pre-check on pairs in list order, then an exact
  cheap exclusion, then highway-env's own `are_polygons_intersecting` for every pair near
  contact, the ego's included, so no collision is missed or invented.

Rows 0..K-1 are the laps' egos; the traffic rows follow, lap by lap in the order `Road.vehicles`
would hold them (the relative order of a lap's rows is its list order), so sequential rules (the
abort rule, impacts, recycling) see the same order. Nothing reaches across laps: neighbour keys
and collision pairs are per lap, and each lap has its own random generator. A lap that is not
stepped does not move. So a lap gives the same trajectory whatever laps share the arrays, and
the same as the stock core (tested bitwise over laps).

`FastTraffic` is one lap's `TrafficCore` (`FastTraffic(road, params, rng)` makes a one-lap
core); `ArrayEgo` is that lap's ego, a highway-env vehicle whose state lives in the rows.
`road.vehicles` holds only the ego while simulating; `sync_render` fills it for drawing. The
road must be one straight segment of parallel lanes along +x, long enough that vehicles stay on
it (highway-env's on-lane test also bounds x; the env's road exceeds the lap plus the window).
"""

from __future__ import annotations

import math

import numpy as np
from highway_env import utils
from highway_env.road.lane import AbstractLane, StraightLane
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from lcbench.env import idm
from lcbench.env import traffic_kernels as kernels
from lcbench.env.ego import (
    EgoVehicle,
    clip_commands,
    code_leader,
    code_speed_command,
    speed_commands,
)
from lcbench.env.traffic import StepEvents, TrafficCore, TrafficParams, TrafficSnapshot, lane_of

_FIELDS = ("x", "y", "h", "v", "tv", "delta", "timer", "ix", "iy", "length", "width", "diag")
_INT_FIELDS = ("lane", "tlane", "uid", "lap")
_BOOL_FIELDS = ("pending", "wreck")  # an impact to apply at the next step; a struck car
BOX_M = (5.5, 2.5)  # the published code's collision box, |dx| and |dy| centre to centre


def road_geometry(road: Road) -> tuple:
    """What the laps of one core must share: the segment, lane centres, widths and extent."""
    ((a, ends),) = road.network.graph.items()
    ((b, lanes),) = ends.items()
    return (a, b, tuple((*lane.start, *lane.end, lane.width) for lane in lanes))


class FastLaps:
    """The rows of K laps: traffic and egos, stepped together (`step(active, dt)`)."""

    def __init__(self, laps: int, road: Road):
        self.laps = laps
        self._read_road(road)
        vehicle = IDMVehicle  # MOBIL's and the lateral controller's constants
        self.acc_max = float(vehicle.ACC_MAX)
        self.politeness = float(vehicle.POLITENESS)
        self.min_gain = float(vehicle.LANE_CHANGE_MIN_ACC_GAIN)
        self.max_braking = float(vehicle.LANE_CHANGE_MAX_BRAKING_IMPOSED)
        self.change_delay = float(vehicle.LANE_CHANGE_DELAY)
        self.kp_lateral = float(vehicle.KP_LATERAL)
        self.kp_heading = float(vehicle.KP_HEADING)
        self.max_steering = float(vehicle.MAX_STEERING_ANGLE)
        self.views: list[FastTraffic | None] = [None] * laps
        self.ego_crashed = np.zeros(laps, dtype=bool)
        self._all_active = np.ones(laps, dtype=bool)
        self.missing = np.zeros(laps, dtype=np.int64)  # each lap's cars it could not respawn
        self._decide_constants: np.ndarray | None = None
        # the published code's world, as options (one per core: every lap has the same config)
        self.sees_ego, self.struck_stay, self.box = True, False, False
        self.code_rule, self.lag_s, self.lag_steps = False, 0.0, 0
        self.planned = np.zeros((laps, 0))  # the code rule's commands, lag_steps ahead
        self.plan_at = np.zeros(laps, dtype=np.int64)
        # the egos' speed rule, per lap (set by each lap's ego)
        self.cruise, self.accel, self.follow = np.zeros(laps), np.zeros(laps), np.zeros(laps)
        self.dt = 1.0
        self._next_uid = 1
        self._delta_cache: tuple | None = None
        self._lists: tuple | None = None
        self._resize(0)
        ego = {name: [0.0] * laps for name in ("x", "y", "h", "v", "tv", "timer")}
        ego.update(lane=[0] * laps, tlane=[0] * laps, lap=list(range(laps)))
        ego = self._with_shape(ego, EgoVehicle)
        self._append(ego)

    # ------------------------------------------------------------------ road geometry
    def _read_road(self, road: Road) -> None:
        """The straight parallel lanes of the road's single segment; anything else is refused."""
        graph = road.network.graph
        segments = [(a, b) for a in graph for b in graph[a]]
        if len(segments) != 1:
            raise ValueError("FastTraffic needs a road of exactly one straight segment")
        self.segment = segments[0]
        lanes: list[AbstractLane] = graph[self.segment[0]][self.segment[1]]
        for lane in lanes:
            if not isinstance(lane, StraightLane) or lane.heading != lanes[0].heading:
                raise ValueError("FastTraffic needs straight parallel lanes")
            if lane.start[0] != lanes[0].start[0] or lane.length != lanes[0].length:
                raise ValueError("FastTraffic needs lanes with a common start and length")
            if lane.direction[0] != 1.0 or lane.direction[1] != 0.0:
                raise ValueError("FastTraffic needs lanes along +x")
        self.n_lanes = len(lanes)
        self.lane_y = np.array([lane.start[1] for lane in lanes], dtype=float)
        self.lane_width = np.array([lane.width for lane in lanes], dtype=float)
        self.band_half = self.lane_width / 2 + 1.0  # on_lane(margin=1) in neighbour_vehicles
        self.x0 = float(lanes[0].start[0])
        self.lane_length = float(lanes[0].length)
        self.lane_heading = float(lanes[0].heading)
        self.geometry = road_geometry(road)
        # Neighbour sort key (lap * lanes + lane) * span + x: the span exceeds any x a vehicle
        # can have, so no key of one (lap, lane) reaches another's.
        self._key_span = 4.0 * (abs(self.x0) + self.lane_length) + 1.0e4
        limits = [lane.speed_limit for lane in lanes]
        self.speed_limit = np.array([np.inf if s is None else s for s in limits], dtype=float)
        self._lane_y_list = self.lane_y.tolist()
        self._lane_width_list = self.lane_width.tolist()

    # ------------------------------------------------------------------ rows
    def _resize(self, n: int) -> None:
        for name in _FIELDS:
            setattr(self, name, np.zeros(n))
        for name in _INT_FIELDS:
            setattr(self, name, np.zeros(n, dtype=np.int64))
        for name in _BOOL_FIELDS:
            setattr(self, name, np.zeros(n, dtype=bool))
        self._changed()

    def _append(self, rows: dict[str, list]) -> None:
        count = len(rows["x"])
        rows = {**rows, "uid": list(range(self._next_uid, self._next_uid + count))}
        self._next_uid += count
        defaults = {"ix": 0.0, "iy": 0.0}
        for name in _FIELDS + _INT_FIELDS:
            values = rows.get(name, [defaults.get(name, 0.0)] * count)
            old = getattr(self, name)
            setattr(self, name, np.concatenate([old, np.asarray(values, dtype=old.dtype)]))
        for name in _BOOL_FIELDS:
            setattr(self, name, np.concatenate([getattr(self, name), np.zeros(count, dtype=bool)]))
        self._changed()

    def _delete(self, rows) -> None:
        for name in _FIELDS + _INT_FIELDS + _BOOL_FIELDS:
            setattr(self, name, np.delete(getattr(self, name), rows))
        self._changed()

    def _changed(self) -> None:
        """Refresh what is derived from the rows after a spawn or a removal."""
        self._lists = None
        self._delta_cache = None
        self._any_pending = bool(self.pending.any())
        self._diag_list = self.diag.tolist()
        self._length_list = self.length.tolist()
        self._width_list = self.width.tolist()
        self._max_diag = max(self._diag_list, default=0.0)
        self._half_length = self.length / 2
        self._traffic = np.arange(self.laps, len(self.x))
        self._lap_rows = None

    def lap_rows(self, lap: int) -> np.ndarray:
        """The traffic rows of a lap, in its list order."""
        if self._lap_rows is None:
            traffic_laps = self.lap[self.laps :]
            self._lap_rows = [
                np.flatnonzero(traffic_laps == k) + self.laps for k in range(self.laps)
            ]
        return self._lap_rows[lap]

    def clear_lap(self, lap: int) -> None:
        self._delete(self.lap_rows(lap))

    @staticmethod
    def _with_shape(rows: dict, cls: type[Vehicle]) -> dict:
        count = len(rows["x"])
        rows.setdefault("delta", [float(getattr(cls, "DELTA", IDMVehicle.DELTA))] * count)
        rows["length"] = [float(cls.LENGTH)] * count
        rows["width"] = [float(cls.WIDTH)] * count
        rows["diag"] = [float(np.sqrt(cls.LENGTH**2 + cls.WIDTH**2))] * count
        return rows

    def traffic_rows(self, lap: int, cars: list[tuple[float, int, float, float, float]]):
        """Rows for new IDM vehicles (x, lane, speed, desired, timer) at their lane centre."""
        y = np.array([self._lane_y_list[lane] for _, lane, _, _, _ in cars])
        rows = {
            "x": [float(x) for x, *_ in cars],
            "y": y.tolist(),
            "h": [self.lane_heading] * len(cars),
            "v": [speed for _, _, speed, _, _ in cars],
            "tv": [desired if desired else speed for _, _, speed, desired, _ in cars],
            "timer": [timer for *_, timer in cars],
            "lane": self._closest_lane(y).tolist(),
            "tlane": [lane for _, lane, _, _, _ in cars],
            "lap": [lap] * len(cars),
        }
        return self._with_shape(rows, IDMVehicle)

    def _closest_lane(self, y: np.ndarray) -> np.ndarray:
        """`RoadNetwork.get_closest_lane_index` on parallel straight lanes (first lane on ties)."""
        return np.abs(y[:, None] - self.lane_y[None, :]).argmin(axis=1)

    # ------------------------------------------------------------------ one step of all laps
    def step(self, active: np.ndarray, dt: float) -> list[StepEvents | None]:
        """Act, integrate, collide and resolve for the laps where `active` (K,) is True; the
        other laps' rows stay as they are. Returns each active lap's events (None elsewhere)."""
        ego_acc = self._ego_acceleration(active)  # the egos act first, as in Road.act
        acceleration = np.concatenate((ego_acc, self.decide(active)))
        steering = self._steering(None, self.tlane, self.struck_stay)
        self._integrate(acceleration, steering, dt, active)
        self._lists = None
        crashed = self._collide(dt, active)
        busy = self._laps_to_resolve(active, crashed)
        # by uid: resolving one lap deletes and appends rows, which moves the other laps' rows
        crashed_uids = {lap: self.uid[rows].tolist() for lap, rows in crashed.items()}
        return [
            None
            if not on
            else self.views[lap]._resolve(crashed_uids.get(lap, []))
            if busy[lap]
            else StepEvents()
            for lap, on in enumerate(active.tolist())
        ]

    def _laps_to_resolve(self, active: np.ndarray, crashed: dict) -> np.ndarray:
        """Laps with something to resolve: a crash, a missing car, a car out of its window."""
        lo, hi = self.views[0].params.window
        busy = kernels.laps_to_resolve(
            self.x, self.lap, float(lo), float(hi), self.ego_crashed, self.missing, active
        )
        for lap in crashed:
            busy[lap] = active[lap]
        return busy

    def _ego_acceleration(self, active: np.ndarray) -> np.ndarray:
        """EgoVehicle.act's speed rule for every ego row: lcbench's behind its nearest leader,
        or the published code's through its planned path (`lcbench.env.ego`)."""
        k, v = self.laps, self.v[: self.laps]
        if not self.code_rule:
            gap, lead_speed = self._ego_gaps()
            return speed_commands(
                v, gap, lead_speed, self.cruise, self.accel, self.follow, self.dt, active
            )
        t = self._traffic
        bands = np.array(self._row_lists()[4])
        ahead, lead = code_leader(
            self.x[:k],
            v,
            self.tlane[:k],
            np.broadcast_to(self.x[t], (k, len(t))),
            np.broadcast_to(self.v[t], (k, len(t))),
            np.broadcast_to(bands[t], (k, len(t))),
            self.lap[t][None, :] == np.arange(k)[:, None],
            self.follow,
            self.lag_s,
        )
        command = code_speed_command(v, ahead, lead, self.accel)
        if self.lag_steps:
            laps = np.flatnonzero(active)
            at = self.plan_at[laps]
            planned = self.planned[laps, at]
            self.planned[laps, at] = command[laps]
            self.plan_at[laps] = (at + 1) % self.lag_steps
            command = np.zeros(k)
            command[laps] = planned
        return clip_commands(command, v, self.cruise, self.dt, active)

    def _ego_gaps(self) -> tuple[np.ndarray, np.ndarray]:
        """Bumper-to-bumper gap and speed of each ego's nearest traffic car ahead in its band or
        its target lane (the first in list order among equals; the lower lane on a tie; inf
        where none), as EgoVehicle.gap_ahead with the traffic core's `leader`."""
        return kernels.ego_gaps(self.x, self.y, self.v, self.lap, self.tlane, self.length,
                                self.laps, self._lane_width_list[0], self.n_lanes)  # fmt: skip

    # ------------------------------------------------------------------ traffic decisions
    def decide(self, active: np.ndarray | None = None) -> np.ndarray:
        """IDMVehicle.act for every traffic row: updates target lanes and timers in place, for
        the rows of `active` laps only (None: all). Returns the traffic rows' acceleration
        commands; their steering follows from the target lanes (`_steering`).

        MOBIL's `change_lane_policy` (timer, side lanes, politeness, minimum gain, maximum
        imposed braking; the right lane wins when both qualify), the abort rule in list order
        (a vehicle earlier in the list has already acted this step), IDM behind the
        `neighbour_vehicles` leader (a vehicle is on a lane when its centre is within half a
        lane width plus 1 m of the lane centre, so one mid lane-change is seen in both lanes),
        the min over current and target lane while changing, the ACC_MAX clip: see
        `kernels.decide`. Here: the functions the kernel must not compute (cos, sin, power)."""
        if len(self.x) == self.laps:
            return np.zeros(0)
        c, s = np.cos(self.h), np.sin(self.h)
        ratio = kernels.speed_ratio(self.v, self.tv, self.lane, self.speed_limit)
        deltas, didx = self._deltas()
        if len(deltas) == 1:
            free = idm.free_road(ratio, float(deltas[0]))[:, None]
        else:
            free = idm.free_road(ratio[:, None], deltas[None, :])
        if active is None:
            active = self._all_active
        return kernels.decide(
            self.x, self.y, self.v, c, s, free, didx, self.lane, self.tlane, self.timer,
            self.lap, active, self.wreck, self.lane_y, self.lane_width, self.band_half,
            self._constants, self._flags,
        )  # fmt: skip

    def _deltas(self) -> tuple[np.ndarray, np.ndarray]:
        """The traffic's distinct IDM exponents and each row's index among them (one, the
        usual case: every car has IDMVehicle's)."""
        if self._delta_cache is None:
            deltas, index = np.unique(self.delta[self.laps :], return_inverse=True)
            didx = np.zeros(len(self.x), dtype=np.int64)
            didx[self.laps :] = index
            self._delta_cache = (deltas, didx)
        return self._delta_cache

    @property
    def _constants(self) -> np.ndarray:
        """`kernels.decide`'s numbers (fixed for the core's life, read once)."""
        if self._decide_constants is None:
            self._decide_constants = np.array(
                [
                    self.laps,
                    self.n_lanes,
                    self._key_span,
                    self.change_delay,
                    self.politeness,
                    self.min_gain,
                    self.max_braking,
                    self.acc_max,
                    self.x0,
                    self.lane_length + AbstractLane.VEHICLE_LENGTH,
                ]
            )
        return self._decide_constants

    @property
    def _flags(self) -> tuple[bool, bool]:
        return (self.sees_ego, self.struck_stay)

    def _steering(self, rows: np.ndarray | None, tlane: np.ndarray, wrecks_stop: bool = False):
        """ControlledVehicle.steering_control of `rows` (None: all) towards their target lanes
        `tlane` (with `wrecks_stop`, Vehicle.clip_actions' 0 for a crashed car)."""
        y, v, h, half, wreck = self.y, self.v, self.h, self._half_length, self.wreck
        if rows is not None:
            y, v, h, half, wreck = y[rows], v[rows], h[rows], half[rows], wreck[rows]
        v_nz, lateral = kernels.steering_lateral(y, v, tlane, self.lane_y, self.kp_lateral)
        slip = kernels.steering_heading(
            np.arcsin(lateral), h, v_nz, half, self.lane_heading, self.kp_heading
        )
        steering = np.arctan(2 * np.tan(np.arcsin(slip)))
        return kernels.clip_steering(steering, self.max_steering, wreck, wrecks_stop)

    # ------------------------------------------------------------------ dynamics
    def _integrate(self, acceleration, steering, dt: float, active: np.ndarray) -> None:
        """Vehicle.step (clip_actions, bicycle model, impacts, lane) of every row, IDMVehicle.step's
        timer of the traffic; the rows of laps not `active` stay as they are."""
        kernels.clip_actions(acceleration, self.v, self.wreck, self.struck_stay,
                             Vehicle.MAX_SPEED, Vehicle.MIN_SPEED)  # fmt: skip
        beta = np.arctan(1 / 2 * np.tan(steering))
        course = self.h + beta
        kernels.integrate(
            self.x, self.y, self.h, self.v, self.timer, self.lane, np.cos(course), np.sin(course),
            np.sin(beta), acceleration, self._half_length, dt, active, self.lap, self.pending,
            self.ix, self.iy, self.lane_y,
        )  # fmt: skip

    def _row_lists(self) -> tuple[list, ...]:
        """x, y, heading, speed and centre lane of every row as Python lists (scalar work)."""
        if self._lists is None:
            lanes = lane_of(self.y, self.lane_width[0], self.n_lanes)
            self._lists = (
                self.x.tolist(),
                self.y.tolist(),
                self.h.tolist(),
                self.v.tolist(),
                lanes.tolist(),
            )
        return self._lists

    def _collide(self, dt: float, active: np.ndarray) -> dict[int, list[int]]:
        """Road.step's pairwise handle_collisions in the active laps; the crashed traffic rows
        per lap (the egos' crashes go to `ego_crashed`).

        Pairs come in list order (i < j). `kernels.collision_candidates` leaves the pairs near
        contact (about one step in a hundred); each goes to highway-env's own
        `are_polygons_intersecting`, so its verdict and impact are exactly highway-env's.
        A vehicle with a pending impact crashed while stepping.
        """
        laps = self.laps
        crashed: list[int] = []
        if self._any_pending:
            hit = self.pending & active[self.lap]
            for row in hit.nonzero()[0].tolist():
                if row < laps:
                    self.ego_crashed[row] = True
                else:
                    crashed.append(row)
            self.pending &= ~hit
            self._any_pending = bool(self.pending.any())
        pairs = kernels.collision_candidates(
            self.x, self.y, self.h, self.v, self.lap, self.diag, self.length, self.width, active,
            dt, laps, self.box, BOX_M,
        )  # fmt: skip
        for a, b, box_contact in zip(*pairs, strict=True):
            if box_contact:  # the published code's box, no physics of a contact
                self.ego_crashed[a] = True
                if b not in crashed:
                    crashed.append(b)
                continue
            hit, will_hit, shift = utils.are_polygons_intersecting(
                self._polygon(a),
                self._polygon(b),
                self._velocity(a) * dt,
                self._velocity(b) * dt,
            )
            if will_hit:
                self._set_impact(a, shift / 2)
                self._set_impact(b, -shift / 2)
            if hit:
                if a < laps:
                    self.ego_crashed[a] = True
                elif a not in crashed:
                    crashed.append(a)
                if b not in crashed:
                    crashed.append(b)
        by_lap: dict[int, list[int]] = {}
        for row in sorted(crashed):
            by_lap.setdefault(int(self.lap[row]), []).append(row)
        return by_lap

    def _set_impact(self, row: int, shift: np.ndarray) -> None:
        """Vehicle.impact: applied (and the vehicle crashed) at its next step."""
        self.ix[row], self.iy[row] = shift
        self.pending[row] = True
        self._any_pending = True

    def _polygon(self, row: int) -> np.ndarray:
        """RoadObject.polygon of a row."""
        length, width = self.length[row], self.width[row]
        points = np.array(
            [
                [-length / 2, -width / 2],
                [-length / 2, +width / 2],
                [+length / 2, +width / 2],
                [+length / 2, -width / 2],
            ]
        ).T
        c, s = np.cos(self.h[row]), np.sin(self.h[row])
        rotation = np.array([[c, -s], [s, c]])
        points = (rotation @ points).T + np.tile(np.array([self.x[row], self.y[row]]), (4, 1))
        return np.vstack([points, points[0:1]])

    def _velocity(self, row: int) -> np.ndarray:
        return self.v[row] * np.array([np.cos(self.h[row]), np.sin(self.h[row])])

    def touching(self, a: int, b: int) -> bool:
        gap = math.sqrt((self.x[a] - self.x[b]) ** 2 + (self.y[a] - self.y[b]) ** 2)
        return bool(gap <= (self.diag[a] + self.diag[b]) / 2 + 1.0)


class FastTraffic(TrafficCore):
    """One lap of a `FastLaps` core as a `TrafficCore`: the same traffic as `HighwayEnvTraffic`.

    `FastTraffic(road, params, rng)` owns a core of one lap; `core` and `lap` attach it to a
    lap of a core shared with other laps.
    """

    def __init__(
        self,
        road: Road,
        params: TrafficParams,
        rng: np.random.Generator,
        core: FastLaps | None = None,
        lap: int = 0,
    ):
        super().__init__(road, params, rng)
        self.core = core if core is not None else FastLaps(1, road)
        if core is not None and road_geometry(road) != core.geometry:
            raise ValueError("every lap of a FastLaps core needs the same road")
        self.lap = lap
        self.core.views[lap] = self
        self.core.sees_ego = params.traffic_sees_ego
        self.core.struck_stay = params.struck_cars_stay
        self.core.box = params.collision_shape == "box"
        self._missing = 0
        self._render: dict[int, IDMVehicle] = {}

    @property
    def _missing(self) -> int:
        """Cars of this lap's count that found no free slot yet (`FastLaps.missing`)."""
        return int(self.core.missing[self.lap])

    @_missing.setter
    def _missing(self, value: int) -> None:
        self.core.missing[self.lap] = value

    # ------------------------------------------------------------------ the ego
    def make_ego(self, lane_index, x: float, speed: float, **rule) -> ArrayEgo:
        """The lap's ego: an `EgoVehicle` whose state is the lap's ego row."""
        return ArrayEgo(self, lane_index, x, speed, **rule)

    def load_vehicles(self, ego: Vehicle, vehicles: list[ControlledVehicle]) -> None:
        """Copy the state of highway-env vehicles (any scene, any ego) into the rows, to compare
        decisions with highway-env's own."""
        core, row = self.core, self.lap
        core.clear_lap(self.lap)
        core.x[row], core.y[row] = ego.position
        core.h[row], core.v[row] = ego.heading, ego.speed
        core.tv[row] = getattr(ego, "target_speed", 0)
        core.lane[row] = ego.lane_index[2]
        target = getattr(ego, "target_lane_index", None)
        # Only ControlledVehicles count in the abort rule; -1 matches no lane.
        core.tlane[row] = target[2] if isinstance(ego, ControlledVehicle) and target else -1
        rows: dict[str, list] = {
            name: [] for name in ("x", "y", "h", "v", "tv", "lane", "tlane", "timer", "delta")
        }
        for vehicle in vehicles:
            rows["x"].append(float(vehicle.position[0]))
            rows["y"].append(float(vehicle.position[1]))
            rows["h"].append(float(vehicle.heading))
            rows["v"].append(float(vehicle.speed))
            rows["tv"].append(float(vehicle.target_speed))
            rows["lane"].append(int(vehicle.lane_index[2]))
            rows["tlane"].append(int(vehicle.target_lane_index[2]))
            rows["timer"].append(float(vehicle.timer))
            rows["delta"].append(float(vehicle.DELTA))
        rows["lap"] = [self.lap] * len(vehicles)
        if vehicles:
            core._append(core._with_shape(rows, IDMVehicle))

    # ------------------------------------------------------------------ TrafficCore
    def populate(self, ego: Vehicle) -> None:
        self.ego = ego
        self.road.vehicles = [ego]
        self._render = {}
        self._missing = 0
        self._forget_contacts()
        self.core.clear_lap(self.lap)
        self.core.ego_crashed[self.lap] = False
        ego_x, ego_speed = float(ego.position[0]), float(ego.speed)
        cars = []
        for x, lane, desired in self._initial_slots(ego_x):
            initial = desired if x > ego_x else min(desired, 0.5 * desired + ego_speed)
            cars.append((x, lane, initial, desired, self._timer()))
        if cars:
            self.core._append(self.core.traffic_rows(self.lap, cars))

    def place(self, vehicles: list[tuple[float, int, float, float]]) -> None:
        self._forget_contacts()
        self.core.clear_lap(self.lap)
        cars = [(x, lane, speed, desired, self._timer()) for x, lane, speed, desired in vehicles]
        if cars:
            self.core._append(self.core.traffic_rows(self.lap, cars))

    def _timer(self) -> float:
        return float(self.rng.uniform(0.0, IDMVehicle.LANE_CHANGE_DELAY))

    @property
    def count(self) -> int:
        """Number of traffic vehicles of the lap."""
        return len(self.core.lap_rows(self.lap))

    @property
    def spawned(self) -> int:
        """Vehicles the core created so far, the egos included (respawns add to it)."""
        return self.core._next_uid - 1

    def step(self, dt: float) -> StepEvents:
        """Step this lap alone (the other laps of a shared core wait)."""
        active = np.zeros(self.core.laps, dtype=bool)
        active[self.lap] = True
        return self.core.step(active, dt)[self.lap]

    def _resolve(self, crashed_uids: list[int]) -> StepEvents:
        """HighwayEnvTraffic.step's resolution: count, report, recycle (same order, same RNG).

        Traffic-traffic collisions are reported once per touching pair, at its midpoint. With
        `struck_cars_stay` the lap's wrecks count as crashed (highway-env keeps their flag) and
        the crashed rows become wrecks instead of being recycled.
        """
        core, ego = self.core, self.lap
        crashed = [int(np.flatnonzero(core.uid == uid)[0]) for uid in crashed_uids]
        if core.struck_stay:
            rows = core.lap_rows(self.lap)
            crashed = sorted(set(crashed) | set(rows[core.wreck[rows]].tolist()))
        ego_crashed, hits = bool(core.ego_crashed[ego]), []
        if ego_crashed:
            hits = [row for row in crashed if core.touching(row, ego)]
            core.ego_crashed[ego] = False
            core.pending[ego] = False
            core.ix[ego] = core.iy[ego] = 0.0
            core._any_pending = bool(core.pending.any())
        others = [row for row in crashed if row not in hits]
        uid = core.uid.tolist() if crashed else []
        pairs = {
            (uid[a], uid[b]): float(core.x[a] + core.x[b]) / 2
            for k, a in enumerate(others)
            for b in others[k + 1 :]
            if core.touching(a, b)
        }
        events = self._events(ego_crashed, {uid[row] for row in hits}, pairs)
        if core.struck_stay:
            core.wreck[crashed] = True
        elif crashed:
            ego_x = float(core.x[ego])
            for gone in core.uid[crashed].tolist():
                row = int(np.flatnonzero(core.uid == gone)[0])
                self._recycle(row, ahead=bool(core.x[row] < ego_x))
        self._recycle_out_of_window()
        return events

    def _recycle_out_of_window(self) -> None:
        while self._missing and self._spawn(ahead=bool(self.rng.integers(2))):
            self._missing -= 1
        rows = self.core.lap_rows(self.lap)
        if not len(rows):
            return
        x = self.core.x
        ego_x = x[self.lap]
        lo, hi = ego_x + self.params.window[0], ego_x + self.params.window[1]
        traffic_x = x[rows]
        if traffic_x.min() >= lo and traffic_x.max() <= hi:
            return
        out = [
            (uid, xv)
            for uid, xv in zip(self.core.uid[rows].tolist(), traffic_x.tolist(), strict=True)
            if xv < lo or xv > hi
        ]
        for uid, xv in out:
            row = int(np.flatnonzero(self.core.uid == uid)[0])
            self._recycle(row, ahead=xv < lo)

    def _recycle(self, row: int, ahead: bool) -> None:
        """Move a vehicle to the other end of the window, or drop it if there is no room now."""
        self.core._delete(row)
        if not self._spawn(ahead):
            self._missing += 1

    def _spawn(self, ahead: bool) -> bool:
        slot = self._respawn_slot(float(self.core.x[self.lap]), ahead)
        if slot is None:
            return False
        x, lane = slot
        desired = float(self.rng.uniform(*self.params.speed_range))
        row = self.core.traffic_rows(self.lap, [(x, lane, desired, desired, self._timer())])
        self.core._append(row)
        return True

    # ------------------------------------------------------------------ views
    def snapshot(self) -> TrafficSnapshot:
        core, rows = self.core, self.core.lap_rows(self.lap)
        y = core.y[rows]
        return TrafficSnapshot(
            x=core.x[rows],
            y=y,
            speed=core.v[rows],
            lane=lane_of(y, self.params.lane_width, self.params.lanes_count),
            length=core.length[rows],
        )

    def leader(self, x: float, lane: int) -> tuple[float, float] | None:
        """As HighwayEnvTraffic.leader (the first of equals in list order), in plain Python."""
        xs, _, _, vs, lanes = self.core._row_lists()
        best = None
        for row in self.core.lap_rows(self.lap).tolist():
            dx = xs[row] - x
            if dx > 0 and lanes[row] == lane and (best is None or dx < best[0]):
                best = (dx, vs[row])
        return best

    def sync_render(self) -> None:
        """Put one highway-env IDMVehicle per row on the road, where the arrays have it.

        The objects persist per vehicle between renders (only drawn, never stepped), so a
        render costs a few attribute writes per vehicle.
        """
        core = self.core
        vehicles: list[Vehicle] = [self.ego]
        alive = {}
        for row in core.lap_rows(self.lap).tolist():
            uid = int(core.uid[row])
            vehicle = self._render.get(uid)
            lane_index = (*core.segment, int(core.lane[row]))
            if vehicle is None:
                vehicle = IDMVehicle(
                    self.road,
                    [core.x[row], core.y[row]],
                    heading=float(core.h[row]),
                    speed=float(core.v[row]),
                    target_lane_index=(*core.segment, int(core.tlane[row])),
                    target_speed=float(core.tv[row]),
                )
            vehicle.position = np.array([core.x[row], core.y[row]])
            vehicle.heading = float(core.h[row])
            vehicle.speed = float(core.v[row])
            vehicle.lane_index = lane_index
            vehicle.lane = self.road.network.get_lane(lane_index)
            vehicle.target_lane_index = (*core.segment, int(core.tlane[row]))
            vehicle.timer = float(core.timer[row])
            if self.road.record_history:  # show_trajectories: one trail point per render
                vehicle.history.appendleft(Vehicle.create_from(vehicle))
            alive[uid] = vehicle
            vehicles.append(vehicle)
        if self.road.record_history:
            self.ego.history.appendleft(Vehicle.create_from(self.ego))
        self._render = alive
        self.road.vehicles = vehicles


class ArrayEgo(EgoVehicle):
    """The ego of a `FastTraffic` lap: an `EgoVehicle` whose state is the lap's ego row, so the
    env, the viewer and hand-built scenes read and write it as a highway-env vehicle, while the
    core steps it with the traffic (its `act` and `step` are the core's)."""

    def __init__(self, traffic: FastTraffic, lane_index, x: float, speed: float, **rule):
        self._core, self._row = traffic.core, traffic.lap
        road = traffic.road
        super().__init__(
            road,
            road.network.get_lane(lane_index).position(x, 0.0),
            speed=speed,
            target_lane_index=lane_index,
            **rule,
        )
        core, row = self._core, self._row
        core.cruise[row], core.accel[row] = self.cruise_speed, self.accel_rate
        core.follow[row], core.dt = self.follow_distance, self.dt
        core.tv[row] = self.target_speed
        core.code_rule, core.lag_s = self.rule == "original_code", self.lag_s
        if core.planned.shape[1] != self.lag_steps:
            core.lag_steps = self.lag_steps
            core.planned = np.zeros((core.laps, self.lag_steps))
        core.planned[row], core.plan_at[row] = 0.0, 0  # the planned path starts as "hold"

    def _field(name: str, doc: str):  # a property factory, used in the class body only
        def get(self):
            return float(getattr(self._core, name)[self._row])

        def put(self, value):
            getattr(self._core, name)[self._row] = value
            self._core._lists = None

        return property(get, put, doc=doc)

    heading = _field("h", "Heading, in the core's row.")
    speed = _field("v", "Speed, in the core's row.")
    del _field

    @property
    def position(self) -> np.ndarray:
        return np.array([self._core.x[self._row], self._core.y[self._row]])

    @property
    def x(self) -> float:
        return float(self._core.x[self._row])

    @property
    def y(self) -> float:
        return float(self._core.y[self._row])

    @position.setter
    def position(self, value) -> None:
        self._core.x[self._row], self._core.y[self._row] = value
        self._core._lists = None

    @property
    def lane_index(self):
        return (*self._core.segment, int(self._core.lane[self._row]))

    @lane_index.setter
    def lane_index(self, value) -> None:
        if value is not None:
            self._core.lane[self._row] = value[2]

    @property
    def lane(self):
        return self.road.network.get_lane(self.lane_index)

    @lane.setter
    def lane(self, value) -> None:
        pass  # derived from lane_index

    @property
    def target_lane_index(self):
        return (*self._core.segment, int(self._core.tlane[self._row]))

    @target_lane_index.setter
    def target_lane_index(self, value) -> None:
        self._core.tlane[self._row] = value[2]

    @property
    def impact(self):
        core, row = self._core, self._row
        return np.array([core.ix[row], core.iy[row]]) if core.pending[row] else None

    @impact.setter
    def impact(self, value) -> None:
        core, row = self._core, self._row
        if value is None:
            core.pending[row] = False
            core.ix[row] = core.iy[row] = 0.0
        else:
            core.ix[row], core.iy[row] = value
            core.pending[row] = True
        core._any_pending = bool(core.pending.any())

    @property
    def crashed(self) -> bool:
        return bool(self._core.ego_crashed[self._row])

    @crashed.setter
    def crashed(self, value: bool) -> None:
        self._core.ego_crashed[self._row] = value

    def act(self, action=None) -> None:
        raise RuntimeError("the fast core steps its egos itself")

    def step(self, dt: float) -> None:
        raise RuntimeError("the fast core steps its egos itself")
