"""A vectorised traffic core: highway-env's IDM/MOBIL vehicles as numpy arrays.

`HighwayEnvTraffic` steps one Python `IDMVehicle` object per car, and `Road.neighbour_vehicles`
scans every car for every car, so a lap costs tens of seconds. `FastTraffic` keeps the same
vehicles as rows of arrays and reproduces, operation for operation, what highway-env does on a
straight multi-lane road:

- `IDMVehicle.act`: MOBIL `change_lane_policy` (timer, side lanes, the abort rule, politeness,
  minimum gain, maximum imposed braking), `ControlledVehicle.steering_control`, IDM
  `acceleration` / `desired_gap` (projected), the min over current and target lane during a
  change, the ACC_MAX clip;
- `Vehicle.step`: the kinematic bicycle model, the MAX_SPEED clip, collision impacts, the
  closest-lane update; `IDMVehicle.step`'s timer;
- `Road.step`'s collisions: the same circle pre-check on pairs in list order, then an exact
  cheap exclusion, then highway-env's own `are_polygons_intersecting` for every pair near
  contact, the ego's included, so no collision is missed or invented.

Row 0 is the ego, whose state is copied from the ego `Vehicle` (the env drives it); rows 1.. are
the traffic in the order `Road.vehicles` would hold them, so sequential rules (the abort rule,
impacts, recycling) see the same order, and the same seed gives the same lap as the stock core
up to float rounding (the tests find them bitwise equal over hundreds of steps).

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

from lcbench.compat import clip_ufunc as _clip
from lcbench.env import idm
from lcbench.env.traffic import StepEvents, TrafficCore, TrafficParams, TrafficSnapshot, lane_of

_FIELDS = ("x", "y", "h", "v", "tv", "delta", "timer", "ix", "iy", "length", "width", "diag")
_INT_FIELDS = ("lane", "tlane", "uid")
_PAD = np.array([-2, -2])


def _not_zero(a: np.ndarray, eps: float = 1e-2) -> np.ndarray:
    """`utils.not_zero`, elementwise."""
    return np.where(np.abs(a) > eps, a, np.where(a >= 0, eps, -eps))


class FastTraffic(TrafficCore):
    """Same traffic as `HighwayEnvTraffic`, simulated with a few numpy calls per step."""

    def __init__(self, road: Road, params: TrafficParams, rng: np.random.Generator):
        super().__init__(road, params, rng)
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
        self._missing = 0
        self._next_uid = 1
        self._render: dict[int, IDMVehicle] = {}
        self._pairs: dict[int, tuple] = {}
        self._traffic_rows_cache = np.zeros(0, dtype=np.int64)
        self._delta_cache: tuple | None = None
        self._lists: tuple | None = None
        self._resize(0)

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
        self.lanes = lanes
        self.n_lanes = len(lanes)
        self.lane_y = np.array([lane.start[1] for lane in lanes], dtype=float)
        self.lane_width = np.array([lane.width for lane in lanes], dtype=float)
        self.band_half = self.lane_width / 2 + 1.0  # on_lane(margin=1) in neighbour_vehicles
        self.x0 = float(lanes[0].start[0])
        self.lane_length = float(lanes[0].length)
        self.lane_heading = float(lanes[0].heading)
        # Neighbour sort key lane * span + x: the span exceeds any x a vehicle can have.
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
        self.pending = np.zeros(n, dtype=bool)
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
        self.pending = np.concatenate([self.pending, np.zeros(count, dtype=bool)])
        self._changed()

    def _delete(self, row: int) -> None:
        for name in _FIELDS + _INT_FIELDS + ("pending",):
            setattr(self, name, np.delete(getattr(self, name), row))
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

    def _traffic_rows(self, cars: list[tuple[float, int, float, float, float]]) -> dict:
        """Rows for new IDM vehicles (x, lane, speed, desired, timer) at their lane centre."""
        positions = [self.lanes[lane].position(x, 0.0) for x, lane, _, _, _ in cars]
        y = np.array([float(p[1]) for p in positions])
        lanes = self._closest_lane(y).tolist()
        rows = {
            "x": [float(p[0]) for p in positions],
            "y": y.tolist(),
            "h": [self.lane_heading] * len(cars),
            "v": [speed for _, _, speed, _, _ in cars],
            "tv": [desired if desired else speed for _, _, speed, desired, _ in cars],
            "timer": [timer for *_, timer in cars],
            "lane": lanes,
            "tlane": [lane for _, lane, _, _, _ in cars],
        }
        return self._with_shape(rows, IDMVehicle)

    @staticmethod
    def _with_shape(rows: dict, cls: type[Vehicle]) -> dict:
        count = len(rows["x"])
        rows.setdefault("delta", [float(getattr(cls, "DELTA", IDMVehicle.DELTA))] * count)
        rows["length"] = [float(cls.LENGTH)] * count
        rows["width"] = [float(cls.WIDTH)] * count
        rows["diag"] = [float(np.sqrt(cls.LENGTH**2 + cls.WIDTH**2))] * count
        return rows

    def _closest_lane(self, y: np.ndarray) -> np.ndarray:
        """`RoadNetwork.get_closest_lane_index` on parallel straight lanes (first lane on ties)."""
        return np.abs(y[:, None] - self.lane_y[None, :]).argmin(axis=1)

    def _set_ego_row(self) -> None:
        ego = self.ego
        self.x[0] = ego.position[0]
        self.y[0] = ego.position[1]
        self.h[0] = ego.heading
        self.v[0] = ego.speed
        self.tv[0] = getattr(ego, "target_speed", 0)
        self.lane[0] = ego.lane_index[2]
        target = getattr(ego, "target_lane_index", None)
        # Only ControlledVehicles count in the abort rule; -1 matches no lane.
        controlled = isinstance(ego, ControlledVehicle) and target is not None
        self.tlane[0] = target[2] if controlled else -1

    def _start(self, ego: Vehicle) -> None:
        self.ego = ego
        self.road.vehicles = [ego]
        self._resize(0)
        self._render = {}
        ego_row = {"x": [0.0], "y": [0.0], "h": [0.0], "v": [0.0], "tv": [0.0], "timer": [0.0]}
        ego_row["lane"] = ego_row["tlane"] = [0]
        ego_row = self._with_shape(ego_row, type(ego))
        ego_row["length"], ego_row["width"] = [float(ego.LENGTH)], [float(ego.WIDTH)]
        ego_row["diag"] = [float(ego.diagonal)]
        self._append(ego_row)
        self._set_ego_row()

    # ------------------------------------------------------------------ TrafficCore
    def populate(self, ego: Vehicle) -> None:
        self._start(ego)
        self._missing = 0
        ego_x, ego_speed = float(ego.position[0]), float(ego.speed)
        cars = []
        for x, lane, desired in self._initial_slots(ego_x):
            initial = desired if x > ego_x else min(desired, 0.5 * desired + ego_speed)
            cars.append((x, lane, initial, desired, self._timer()))
        if cars:
            self._append(self._traffic_rows(cars))

    def place(self, vehicles: list[tuple[float, int, float, float]]) -> None:
        self._start(self.ego)
        cars = [(x, lane, speed, desired, self._timer()) for x, lane, speed, desired in vehicles]
        if cars:
            self._append(self._traffic_rows(cars))

    def load_vehicles(self, ego: Vehicle, vehicles: list[ControlledVehicle]) -> None:
        """Copy the state of highway-env vehicles (an arbitrary scene) into the rows."""
        self._start(ego)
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
        if vehicles:
            self._append(self._with_shape(rows, IDMVehicle))

    def _timer(self) -> float:
        return float(self.rng.uniform(0.0, IDMVehicle.LANE_CHANGE_DELAY))

    @property
    def count(self) -> int:
        """Number of traffic vehicles."""
        return len(self.x) - 1

    @property
    def spawned(self) -> int:
        """Vehicles created so far, the ego included (respawns add to it)."""
        return self._next_uid - 1

    def step(self, dt: float) -> StepEvents:
        ego = self.ego
        ego.act()
        self._set_ego_row()
        acceleration, steering = self.decide()
        self._integrate(acceleration, steering, dt)
        ego.step(dt)
        self._set_ego_row()
        self._lists = None
        crashed = self._collide(dt)
        return self._resolve(crashed)

    # ------------------------------------------------------------------ decisions
    def _neighbours(self, qrow: np.ndarray, qlane: np.ndarray):
        """Front and rear rows (-1 when none) of each query (row, lane), as neighbour_vehicles.

        A vehicle is on a lane when its centre is within half a lane width plus 1 m of the lane
        centre, so one mid lane-change is seen in both lanes. Entries sorted by (lane, x) and
        one searchsorted answer every query; the padding at the end answers "none" both past
        the last entry and before the first (index -1).
        """
        x = self.x
        rows, lanes = np.nonzero(np.abs(self.y[:, None] - self.lane_y) <= self.band_half)
        keys = lanes * self._key_span + x[rows]
        order = keys.argsort(kind="stable")
        srows = np.concatenate((rows[order], _PAD))
        slanes = np.concatenate((lanes[order], _PAD))
        pos = keys[order].searchsorted(qlane * self._key_span + x[qrow])
        fpos = pos + (srows[pos] == qrow)
        front = np.where(slanes[fpos] == qlane, srows[fpos], -1)
        rpos = pos - 1
        rear = np.where(slanes[rpos] == qlane, srows[rpos], -1)
        return front, rear

    def _idm(self, e, f, delta, k: dict, none_behind: bool = True) -> np.ndarray:
        """IDMVehicle.acceleration of rows e behind rows f (-1: none).

        delta is the exponent of the vehicle doing the computing, one per evaluation, or None
        when every vehicle has the same (then the free-road term comes precomputed per row).
        """
        ve = k["v"][e]
        free = k["free"][e] if delta is None else idm.free_road(k["ratio"][e], delta)
        gap = np.maximum(k["x"][f] - k["x"][e], idm.MIN_GAP)  # fronts are never behind
        dv = (k["vx"][e] - k["vx"][f]) * k["c"][e] + (k["vy"][e] - k["vy"][f]) * k["s"][e]
        acc = free - np.where(f < 0, 0.0, idm.interaction(ve, dv, gap))
        if none_behind:
            acc[e < 0] = 0.0
        return acc

    def decide(self) -> tuple[np.ndarray, np.ndarray]:
        """IDMVehicle.act for every traffic row: updates target lanes and timers in place.

        Returns the acceleration and steering commands of the traffic rows (rows 1..).
        """
        n = len(self.x)
        if n == 1:
            return np.zeros(0), np.zeros(0)
        x, v, h, lane, tlane = self.x, self.v, self.h, self.lane, self.tlane
        c, s = np.cos(h), np.sin(h)
        tv = _clip(self.tv, 0.0, self.speed_limit[lane])
        # abs(not_zero(tv)) is max(tv, 0.01) for tv >= 0.
        ratio = np.maximum(v, 0.0) / np.maximum(tv, idm.MIN_GAP)
        k = {"x": x, "v": v, "c": c, "s": s, "vx": v * c, "vy": v * s, "ratio": ratio}
        uniform = self._uniform_delta()
        if uniform is not None:
            k["free"] = idm.free_road(ratio, uniform)
        traffic = self._traffic_index(n)
        t_lane, t_tlane = lane[1:], tlane[1:]
        moving = t_lane != t_tlane
        changing = moving.nonzero()[0] + 1
        firing = (~moving & (self.timer[1:] > self.change_delay)).nonzero()[0] + 1
        nf, nc = len(firing), len(changing)
        polite = self.politeness != 0 and nf > 0

        # One neighbour query for all: own lane, target lane (changing), both side lanes (firing).
        if nf or nc:
            side = lane[firing]
            qrow = np.concatenate((traffic, changing, firing, firing))
            qlane = np.concatenate((t_lane, tlane[changing], side - 1, side + 1))
        else:
            qrow, qlane = traffic, t_lane
        front, rear = self._neighbours(qrow, qlane)
        own_front = front[: n - 1]

        # One IDM evaluation for all the accelerations needed; the computing vehicle's DELTA.
        if nf or nc:
            side_front, side_rear = front[n - 1 + nc :], rear[n - 1 + nc :]
            side_self = np.concatenate((firing, firing))
            e_parts = [traffic, changing, side_rear, side_rear, side_self]
            f_parts = [own_front, front[n - 1 : n - 1 + nc], side_front, side_self, side_front]
            d_parts = [traffic, changing, side_self, side_self, side_self]
            if polite:
                own_rear = rear[firing - 1]
                e_parts += [own_rear, own_rear]
                f_parts += [firing, own_front[firing - 1]]
                d_parts += [firing, firing]
            e, f = np.concatenate(e_parts), np.concatenate(f_parts)
            delta = None if uniform is not None else self.delta[np.concatenate(d_parts)]
        else:
            e, f = traffic, own_front
            delta = None if uniform is not None else self.delta[traffic]
        acc = self._idm(e, f, delta, k, none_behind=nf > 0)  # only side lanes lack a rear
        a_own = acc[: n - 1]
        new_tlane = tlane
        changers = []
        if nf:
            new_tlane, changers = self._mobil(firing, a_own, acc[n - 1 + nc :], 2 * nf)
        if nc:
            new_tlane = self._abort(changing, new_tlane, k)

        # Acceleration: own lane, and the min with the target lane while changing.
        final = a_own
        if nc:  # still changing (not aborted): the min with the target lane's
            still = (new_tlane[changing] != lane[changing]).nonzero()[0]
            if len(still):
                rows = changing[still] - 1
                final[rows] = np.minimum(final[rows], acc[n - 1 : n - 1 + nc][still])
        for row, value in changers:  # new changers: the min with the new leader's
            if value < final[row - 1]:
                final[row - 1] = value
        self.tlane = new_tlane
        final = _clip(final, -self.acc_max, self.acc_max)
        return final, self._steering(new_tlane)

    def _uniform_delta(self) -> float | None:
        """The IDM exponent when all traffic shares it (the usual case), else None."""
        if self._delta_cache is None:
            d = self.delta[1:]
            self._delta_cache = (float(d[0]) if len(d) and (d == d[0]).all() else None,)
        return self._delta_cache[0]

    def _traffic_index(self, n: int) -> np.ndarray:
        if len(self._traffic_rows_cache) != n - 1:
            self._traffic_rows_cache = np.arange(1, n)
        return self._traffic_rows_cache

    def _mobil(self, firing: np.ndarray, a_own: np.ndarray, acc: np.ndarray, m: int):
        """change_lane_policy's MOBIL part for the (few) rows whose timer fired, in Python.

        acc holds, for the left then the right side of each firing row: the new follower's
        acceleration now, the same behind the changer, the changer's own behind its new leader,
        then (with politeness) the old follower's now and after. The right lane wins when both
        qualify, as the stock loop assigns left first and then right. Returns the new target
        lanes and, per changer, its row and its acceleration behind the new leader.
        """
        nf = len(firing)
        accl = acc.tolist()
        nfa, nfpa, spa = accl[:m], accl[m : 2 * m], accl[2 * m : 3 * m]
        rows = firing.tolist()
        lanes = self.lane[firing].tolist()
        xs, ys, vs = self.x[firing].tolist(), self.y[firing].tolist(), self.v[firing].tolist()
        own = a_own[firing - 1].tolist()
        lane_y, lane_width = self._lane_y_list, self._lane_width_list
        s_max = self.lane_length + AbstractLane.VEHICLE_LENGTH
        targets = self.tlane.copy()
        changers = []
        for k, row in enumerate(rows):
            lane, chosen = lanes[k], -1
            s_local = xs[k] - self.x0
            for q, side in ((k, lane - 1), (nf + k, lane + 1)):
                if not 0 <= side < self.n_lanes:
                    continue
                if not (abs(ys[k] - lane_y[side]) <= 2 * lane_width[side] and 0 <= s_local < s_max):
                    continue  # is_reachable_from
                if abs(vs[k]) < 1:
                    continue
                if nfpa[q] < -self.max_braking:
                    continue
                jerk = spa[q] - own[k]
                if self.politeness != 0:
                    ofa, ofpa = accl[3 * m + k], accl[3 * m + nf + k]
                    jerk = jerk + self.politeness * (nfpa[q] - nfa[q] + ofpa - ofa)
                if jerk < self.min_gain:
                    continue
                chosen = q
            if chosen >= 0:
                targets[row] = lane - 1 if chosen < nf else lane + 1
                changers.append((row, spa[chosen]))
        self.timer[firing] = 0.0
        return targets, changers

    def _abort(self, changing: np.ndarray, post: np.ndarray, k: dict) -> np.ndarray:
        """The abort rule, in list order: who changes into my target lane just ahead of me?

        A vehicle earlier in the list has already acted this step (its new target counts), a
        later one has not; an abort changes what later vehicles see, so a rare second pass
        redoes the candidates one by one.
        """
        pre = self.tlane
        n = len(self.x)
        cols = np.arange(n)
        mine = pre[changing]
        d = self.x[None, :] - self.x[changing, None]
        ve = self.v[changing, None]
        dv = (k["vx"][changing, None] - k["vx"][None, :]) * k["c"][changing, None] + (
            k["vy"][changing, None] - k["vy"][None, :]
        ) * k["s"][changing, None]
        d_star = idm.DISTANCE_WANTED + ve * idm.TIME_WANTED + ve * dv / idm.SQRT_AB2
        close = (0 < d) & (d < d_star) & (cols[None, :] != changing[:, None])
        close &= self.lane[None, :] != mine[:, None]
        effective = np.where(cols[None, :] < changing[:, None], post[None, :], pre[None, :])
        abort = (close & (effective == mine[:, None])).any(axis=1)
        if not abort.any():
            return post
        if len(changing) == 1:
            post = post.copy()
            post[changing] = self.lane[changing]
            return post
        post = post.copy()
        for idx, row in enumerate(changing):
            eff = np.where(cols < row, post, pre)
            if (close[idx] & (eff == mine[idx])).any():
                post[row] = self.lane[row]
        return post

    def _steering(self, tlane: np.ndarray) -> np.ndarray:
        """ControlledVehicle.steering_control towards each traffic row's target lane."""
        v, h = self.v[1:], self.h[1:]
        lateral = self.y[1:] - self.lane_y[tlane[1:]]
        v_nz = v if v.min() > 1e-2 else _not_zero(v)
        heading_command = np.arcsin(_clip(-self.kp_lateral * lateral / v_nz, -1.0, 1.0))
        heading_ref = self.lane_heading + _clip(heading_command, -np.pi / 4, np.pi / 4)
        rate = self.kp_heading * (((heading_ref - h) + np.pi) % (2 * np.pi) - np.pi)
        slip = np.arcsin(_clip(self._half_length[1:] / v_nz * rate, -1.0, 1.0))
        steering = np.arctan(2 * np.tan(slip))
        return _clip(steering, -self.max_steering, self.max_steering)

    # ------------------------------------------------------------------ dynamics
    def _integrate(self, acceleration: np.ndarray, steering: np.ndarray, dt: float) -> None:
        """IDMVehicle.step (timer) and Vehicle.step (bicycle model) for the traffic rows."""
        if len(self.x) == 1:
            return
        v = self.v[1:]
        if v.max() > Vehicle.MAX_SPEED or v.min() < Vehicle.MIN_SPEED:  # clip_actions
            acceleration = np.where(
                v > Vehicle.MAX_SPEED,
                np.minimum(acceleration, 1.0 * (Vehicle.MAX_SPEED - v)),
                np.where(
                    v < Vehicle.MIN_SPEED,
                    np.maximum(acceleration, 1.0 * (Vehicle.MIN_SPEED - v)),
                    acceleration,
                ),
            )
        beta = np.arctan(1 / 2 * np.tan(steering))
        course = self.h[1:] + beta
        self.x[1:] += v * np.cos(course) * dt
        self.y[1:] += v * np.sin(course) * dt
        if self._any_pending:
            hit = self.pending.nonzero()[0]
            self.x[hit] += self.ix[hit]
            self.y[hit] += self.iy[hit]
        self.h[1:] += v * np.sin(beta) / self._half_length[1:] * dt
        self.v[1:] += acceleration * dt
        self.timer[1:] += dt
        self.lane[1:] = np.abs(self.y[1:, None] - self.lane_y).argmin(axis=1)

    def _row_lists(self) -> tuple[list, ...]:
        """x, y, heading, speed and centre lane of every row as Python lists (scalar work)."""
        if self._lists is None:
            lanes = lane_of(self.y, self.params.lane_width, self.params.lanes_count)
            self._lists = (
                self.x.tolist(),
                self.y.tolist(),
                self.h.tolist(),
                self.v.tolist(),
                lanes.tolist(),
            )
        return self._lists

    def _pair_index(self, n: int) -> tuple:
        if n not in self._pairs:
            i, j = np.triu_indices(n, 1)
            self._pairs[n] = (i, j, i.tolist(), j.tolist())
        return self._pairs[n]

    def _collide(self, dt: float) -> list[int]:
        """Road.step's pairwise handle_collisions; returns the crashed traffic rows.

        Pairs come in list order (i < j). A vectorised |dx| bound leaves a few pairs; each then
        gets highway-env's circle pre-check (with the first vehicle's speed, as highway-env's),
        and a cheap exact exclusion: the first vehicle's lateral axis is one of the separating-
        axis test's own, so a pair it separates with room to spare neither intersects nor will.
        That removes cars side by side in adjacent lanes, nearly all that is left; the rest
        (a pair near contact, about one step in a hundred) goes to highway-env's own
        `are_polygons_intersecting`, so its verdict and impact are exactly highway-env's.
        Traffic with a pending impact crashed while stepping.
        """
        crashed = self.pending.nonzero()[0].tolist() if self._any_pending else []
        if self._any_pending:
            self.pending[:] = False
            self._any_pending = False
        n = len(self.x)
        if n < 2:
            return crashed
        i, j, il, jl = self._pair_index(n)
        x = self.x
        reach = self._max_diag + float(np.abs(self.v).max()) * dt
        near = (np.abs(x[j] - x[i]) <= reach).nonzero()[0].tolist()
        if not near:
            return crashed
        xs, ys, hs, vs, _ = self._row_lists()
        diag, length, width = self._diag_list, self._length_list, self._width_list
        ego = self.ego
        for p in near:
            a, b = il[p], jl[p]
            dx, dy = xs[b] - xs[a], ys[b] - ys[a]
            if math.sqrt(dx * dx + dy * dy) > (diag[a] + diag[b]) / 2 + vs[a] * dt:
                continue
            ca, sa, cb, sb = math.cos(hs[a]), math.sin(hs[a]), math.cos(hs[b]), math.sin(hs[b])
            va, vb = vs[a] * dt, vs[b] * dt
            sep = abs(ca * dy - sa * dx)
            ext = (
                width[a] / 2
                + length[b] / 2 * abs(sb * ca - cb * sa)
                + width[b] / 2 * abs(cb * ca + sb * sa)
            )
            closing = abs(ca * (va * sa - vb * sb) - sa * (va * ca - vb * cb))
            if sep - ext - closing > 1e-6:
                continue
            first = ego if a == 0 else None
            hit, will_hit, shift = utils.are_polygons_intersecting(
                first.polygon() if first else self._polygon(a),
                self._polygon(b),
                (first.velocity if first else self._velocity(a)) * dt,
                self._velocity(b) * dt,
            )
            if will_hit:
                if a == 0:
                    ego.impact = shift / 2
                else:
                    self._set_impact(a, shift / 2)
                self._set_impact(b, -shift / 2)
            if hit:
                if a == 0:
                    ego.crashed = True
                elif a not in crashed:
                    crashed.append(a)
                if b not in crashed:
                    crashed.append(b)
        return sorted(crashed)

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

    def _resolve(self, crashed: list[int]) -> StepEvents:
        """HighwayEnvTraffic.step's resolution: count, report, recycle (same order, same RNG).

        Traffic-traffic collisions are reported once per touching pair, at its midpoint.
        """
        events = StepEvents()
        ego = self.ego
        if crashed or ego.crashed:
            hits: set[int] = set()
            if ego.crashed:
                hits = {row for row in crashed if self._touching(row, 0)}
                events.ego_collisions = max(len(hits), 1)
                ego.crashed = False
                ego.impact = None
            others = [row for row in crashed if row not in hits]
            events.traffic_collision_x = [
                float(self.x[a] + self.x[b]) / 2
                for k, a in enumerate(others)
                for b in others[k + 1 :]
                if self._touching(a, b)
            ]
            ego_x = float(self.x[0])
            for uid in self.uid[crashed].tolist():
                row = int(np.flatnonzero(self.uid == uid)[0])
                self._recycle(row, ahead=bool(self.x[row] < ego_x))
        self._recycle_out_of_window()
        return events

    def _touching(self, a: int, b: int) -> bool:
        gap = math.sqrt((self.x[a] - self.x[b]) ** 2 + (self.y[a] - self.y[b]) ** 2)
        return bool(gap <= (self.diag[a] + self.diag[b]) / 2 + 1.0)

    def _recycle_out_of_window(self) -> None:
        while self._missing and self._spawn(ahead=bool(self.rng.integers(2))):
            self._missing -= 1
        if len(self.x) == 1:
            return
        xs = self._row_lists()[0]
        lo, hi = xs[0] + self.params.window[0], xs[0] + self.params.window[1]
        traffic_x = xs[1:]
        if min(traffic_x) >= lo and max(traffic_x) <= hi:
            return
        uids = self.uid[1:].tolist()
        out = [(uid, x) for uid, x in zip(uids, traffic_x, strict=True) if x < lo or x > hi]
        for uid, x in out:
            row = int(np.flatnonzero(self.uid == uid)[0])
            self._recycle(row, ahead=x < lo)

    def _recycle(self, row: int, ahead: bool) -> None:
        """Move a vehicle to the other end of the window, or drop it if there is no room now."""
        self._delete(row)
        if not self._spawn(ahead):
            self._missing += 1

    def _spawn(self, ahead: bool) -> bool:
        slot = self._respawn_slot(float(self.x[0]), ahead)
        if slot is None:
            return False
        x, lane = slot
        desired = float(self.rng.uniform(*self.params.speed_range))
        self._append(self._traffic_rows([(x, lane, desired, desired, self._timer())]))
        return True

    # ------------------------------------------------------------------ views
    def snapshot(self) -> TrafficSnapshot:
        y = self.y[1:].copy()
        return TrafficSnapshot(
            x=self.x[1:].copy(),
            y=y,
            speed=self.v[1:].copy(),
            lane=lane_of(y, self.params.lane_width, self.params.lanes_count),
            length=self.length[1:].copy(),
        )

    def leader(self, x: float, lane: int) -> tuple[float, float] | None:
        """As HighwayEnvTraffic.leader (the first of equals in list order), in plain Python."""
        xs, _, _, vs, lanes = self._row_lists()
        best = None
        for row in range(1, len(xs)):
            dx = xs[row] - x
            if dx > 0 and lanes[row] == lane and (best is None or dx < best[0]):
                best = (dx, vs[row])
        return best

    def sync_render(self) -> None:
        """Put one highway-env IDMVehicle per row on the road, where the arrays have it.

        The objects persist per vehicle between renders (only drawn, never stepped), so a
        render costs a few attribute writes per vehicle.
        """
        vehicles: list[Vehicle] = [self.ego]
        alive = {}
        for row in range(1, len(self.x)):
            uid = int(self.uid[row])
            vehicle = self._render.get(uid)
            lane_index = (*self.segment, int(self.lane[row]))
            if vehicle is None:
                vehicle = IDMVehicle(
                    self.road,
                    [self.x[row], self.y[row]],
                    heading=float(self.h[row]),
                    speed=float(self.v[row]),
                    target_lane_index=(*self.segment, int(self.tlane[row])),
                    target_speed=float(self.tv[row]),
                )
            vehicle.position = np.array([self.x[row], self.y[row]])
            vehicle.heading = float(self.h[row])
            vehicle.speed = float(self.v[row])
            vehicle.lane_index = lane_index
            vehicle.lane = self.lanes[lane_index[2]]
            vehicle.target_lane_index = (*self.segment, int(self.tlane[row]))
            vehicle.timer = float(self.timer[row])
            if self.road.record_history:  # show_trajectories: one trail point per render
                vehicle.history.appendleft(Vehicle.create_from(vehicle))
            alive[uid] = vehicle
            vehicles.append(vehicle)
        self._render = alive
        self.road.vehicles = vehicles
