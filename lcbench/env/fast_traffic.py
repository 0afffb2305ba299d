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

from lcbench.compat import clip_ufunc as _clip
from lcbench.env import idm
from lcbench.env.ego import (
    EgoVehicle,
    clip_command,
    code_leader,
    code_speed_command,
    speed_command,
)
from lcbench.env.traffic import StepEvents, TrafficCore, TrafficParams, TrafficSnapshot, lane_of

_FIELDS = ("x", "y", "h", "v", "tv", "delta", "timer", "ix", "iy", "length", "width", "diag")
_INT_FIELDS = ("lane", "tlane", "uid", "lap")
_BOOL_FIELDS = ("pending", "wreck")  # an impact to apply at the next step; a struck car
_PAD = np.array([-2, -2])
BOX_M = (5.5, 2.5)  # the published code's collision box, |dx| and |dy| centre to centre


def _not_zero(a: np.ndarray, eps: float = 1e-2) -> np.ndarray:
    """`utils.not_zero`, elementwise."""
    return np.where(np.abs(a) > eps, a, np.where(a >= 0, eps, -eps))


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
        # the published code's world, as options (one per core: every lap has the same config)
        self.sees_ego, self.struck_stay, self.box = True, False, False
        self.code_rule, self.lag_s, self.lag_steps = False, 0.0, 0
        self.planned = np.zeros((laps, 0))  # the code rule's commands, lag_steps ahead
        self.plan_at = np.zeros(laps, dtype=np.int64)
        # the egos' speed rule, per lap (set by each lap's ego)
        self.cruise, self.accel, self.follow = np.zeros(laps), np.zeros(laps), np.zeros(laps)
        self.dt = 1.0
        self._next_uid = 1
        self._pairs: dict[tuple, tuple] = {}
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
        everyone = bool(active.all())
        ego_acc = self._ego_acceleration(active)  # the egos act first, as in Road.act
        acceleration = np.concatenate((ego_acc, self.decide(None if everyone else active)))
        steering = self._steering(np.arange(len(self.x)), self.tlane)
        if self.struck_stay and self.wreck.any():  # Vehicle.clip_actions of a crashed car
            acceleration = np.where(self.wreck, -1.0 * self.v, acceleration)
            steering = np.where(self.wreck, 0.0, steering)
        self._integrate(acceleration, steering, dt, None if everyone else active[self.lap])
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
        busy = self.ego_crashed.copy()
        busy[list(crashed)] = True
        busy |= np.array([view._missing > 0 for view in self.views])
        traffic = self._traffic
        if len(traffic):
            window = self.views[0].params.window
            gap = self.x[traffic] - self.x[self.lap[traffic]]
            out = (gap < window[0]) | (gap > window[1])
            busy[self.lap[traffic[out]]] = True
        return busy & active

    def _ego_acceleration(self, active: np.ndarray) -> np.ndarray:
        """EgoVehicle.act's speed rule for every ego row: lcbench's behind its nearest leader,
        or the published code's through its planned path (`lcbench.env.ego`)."""
        k, v = self.laps, self.v[: self.laps]
        if not self.code_rule:
            gap, lead_speed = self._ego_gaps()
            acc = speed_command(v, gap, lead_speed, self.cruise, self.accel, self.follow, self.dt)
            return np.where(active, acc, 0.0)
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
        return np.where(active, clip_command(command, v, self.cruise, self.dt), 0.0)

    def _ego_gaps(self) -> tuple[np.ndarray, np.ndarray]:
        """Bumper-to-bumper gap and speed of each ego's nearest traffic car ahead in its band or
        its target lane (the first in list order among equals; the lower lane on a tie; inf
        where none), as EgoVehicle.gap_ahead with the traffic core's `leader`."""
        k, traffic = self.laps, self._traffic
        if not len(traffic):
            inf = np.full(k, np.inf)
            return inf, inf
        lanes = np.array(self._row_lists()[4])
        band, target = lanes[:k], self.tlane[:k]
        dx = self.x[traffic][None, :] - self.x[:k, None]
        ahead = (dx > 0) & (self.lap[traffic][None, :] == np.arange(k)[:, None])
        t_band = lanes[traffic][None, :]
        best, best_speed = np.full(k, np.inf), np.full(k, np.inf)
        for lane in (np.minimum(band, target), np.maximum(band, target)):
            d = np.where(ahead & (t_band == lane[:, None]), dx, np.inf)
            first = d.argmin(axis=1)
            dmin = d[np.arange(k), first]
            better = dmin < best
            best = np.where(better, dmin, best)
            best_speed = np.where(better, self.v[traffic[first]], best_speed)
        return best - self.length[:k], best_speed

    # ------------------------------------------------------------------ traffic decisions
    def _neighbours(self, qrow: np.ndarray, qlane: np.ndarray):
        """Front and rear rows (-1 when none) of each query (row, lane), as neighbour_vehicles.

        A vehicle is on a lane when its centre is within half a lane width plus 1 m of the lane
        centre, so one mid lane-change is seen in both lanes. Entries sorted by (lap, lane, x)
        and one searchsorted answer every query; the padding at the end answers "none" both
        past the last entry and before the first (index -1).
        """
        x = self.x
        rows, lanes = np.nonzero(np.abs(self.y[:, None] - self.lane_y) <= self.band_half)
        if not self.sees_ego:  # the traffic's IDM and MOBIL do not know the egos are there
            keep = rows >= self.laps
            rows, lanes = rows[keep], lanes[keep]
        groups = self.lap[rows] * self.n_lanes + lanes
        keys = groups * self._key_span + x[rows]
        order = keys.argsort(kind="stable")
        srows = np.concatenate((rows[order], _PAD))
        sgroups = np.concatenate((groups[order], _PAD))
        qgroup = self.lap[qrow] * self.n_lanes + qlane
        pos = keys[order].searchsorted(qgroup * self._key_span + x[qrow])
        fpos = pos + (srows[pos] == qrow)
        front = np.where(sgroups[fpos] == qgroup, srows[fpos], -1)
        rpos = pos - 1
        rear = np.where(sgroups[rpos] == qgroup, srows[rpos], -1)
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

    def decide(self, active: np.ndarray | None = None) -> np.ndarray:
        """IDMVehicle.act for every traffic row: updates target lanes and timers in place, for
        the rows of `active` laps only (None: all). Returns the traffic rows' acceleration
        commands; their steering follows from the target lanes (`_steering`)."""
        n, laps = len(self.x), self.laps
        traffic = self._traffic
        if not len(traffic):
            return np.zeros(0)
        x, v, h, lane, tlane = self.x, self.v, self.h, self.lane, self.tlane
        c, s = np.cos(h), np.sin(h)
        tv = _clip(self.tv, 0.0, self.speed_limit[lane])
        # abs(not_zero(tv)) is max(tv, 0.01) for tv >= 0.
        ratio = np.maximum(v, 0.0) / np.maximum(tv, idm.MIN_GAP)
        k = {"x": x, "v": v, "c": c, "s": s, "vx": v * c, "vy": v * s, "ratio": ratio}
        uniform = self._uniform_delta()
        if uniform is not None:
            k["free"] = idm.free_road(ratio, uniform)
        t_lane, t_tlane = lane[laps:], tlane[laps:]
        moving = t_lane != t_tlane
        firing = ~moving & (self.timer[laps:] > self.change_delay)
        if active is not None:  # a lap that waits neither changes its mind nor resets timers
            mine = active[self.lap[laps:]]
            moving, firing = moving & mine, firing & mine
        if self.struck_stay:  # IDMVehicle.act returns at once for a crashed vehicle
            wrecks = self.wreck[laps:]
            moving, firing = moving & ~wrecks, firing & ~wrecks
        changing = moving.nonzero()[0] + laps
        firing = firing.nonzero()[0] + laps
        nf, nc = len(firing), len(changing)
        nt = n - laps
        polite = self.politeness != 0 and nf > 0

        # One neighbour query for all: own lane, target lane (changing), both side lanes (firing).
        if nf or nc:
            side = lane[firing]
            qrow = np.concatenate((traffic, changing, firing, firing))
            qlane = np.concatenate((t_lane, tlane[changing], side - 1, side + 1))
        else:
            qrow, qlane = traffic, t_lane
        front, rear = self._neighbours(qrow, qlane)
        own_front = front[:nt]

        # One IDM evaluation for all the accelerations needed; the computing vehicle's DELTA.
        if nf or nc:
            side_front, side_rear = front[nt + nc :], rear[nt + nc :]
            side_self = np.concatenate((firing, firing))
            e_parts = [traffic, changing, side_rear, side_rear, side_self]
            f_parts = [own_front, front[nt : nt + nc], side_front, side_self, side_front]
            d_parts = [traffic, changing, side_self, side_self, side_self]
            if polite:
                own_rear = rear[firing - laps]
                e_parts += [own_rear, own_rear]
                f_parts += [firing, own_front[firing - laps]]
                d_parts += [firing, firing]
            e, f = np.concatenate(e_parts), np.concatenate(f_parts)
            delta = None if uniform is not None else self.delta[np.concatenate(d_parts)]
        else:
            e, f = traffic, own_front
            delta = None if uniform is not None else self.delta[traffic]
        acc = self._idm(e, f, delta, k, none_behind=nf > 0)  # only side lanes lack a rear
        a_own = acc[:nt]
        new_tlane = tlane
        changers = []
        if nf:
            new_tlane, changers = self._mobil(firing, a_own, acc[nt + nc :], 2 * nf)
        if nc:
            new_tlane = self._abort(changing, new_tlane, k)

        # Acceleration: own lane, and the min with the target lane while changing.
        final = a_own
        if nc:  # still changing (not aborted): the min with the target lane's
            still = (new_tlane[changing] != lane[changing]).nonzero()[0]
            if len(still):
                rows = changing[still] - laps
                final[rows] = np.minimum(final[rows], acc[nt : nt + nc][still])
        for row, value in changers:  # new changers: the min with the new leader's
            if value < final[row - laps]:
                final[row - laps] = value
        self.tlane = new_tlane
        return _clip(final, -self.acc_max, self.acc_max)

    def _uniform_delta(self) -> float | None:
        """The IDM exponent when all traffic shares it (the usual case), else None."""
        if self._delta_cache is None:
            d = self.delta[self.laps :]
            self._delta_cache = (float(d[0]) if len(d) and (d == d[0]).all() else None,)
        return self._delta_cache[0]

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
        own = a_own[firing - self.laps].tolist()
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
        redoes the candidates one by one. Only vehicles of the same lap count.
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
        if not self.sees_ego:
            close &= cols[None, :] >= self.laps
        if self.laps > 1:
            close &= self.lap[None, :] == self.lap[changing, None]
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

    def _steering(self, rows: np.ndarray, tlane: np.ndarray) -> np.ndarray:
        """ControlledVehicle.steering_control of `rows` towards their target lanes `tlane`."""
        v, h = self.v[rows], self.h[rows]
        lateral = self.y[rows] - self.lane_y[tlane]
        v_nz = v if len(v) and v.min() > 1e-2 else _not_zero(v)
        heading_command = np.arcsin(_clip(-self.kp_lateral * lateral / v_nz, -1.0, 1.0))
        heading_ref = self.lane_heading + _clip(heading_command, -np.pi / 4, np.pi / 4)
        rate = self.kp_heading * (((heading_ref - h) + np.pi) % (2 * np.pi) - np.pi)
        slip = np.arcsin(_clip(self._half_length[rows] / v_nz * rate, -1.0, 1.0))
        steering = np.arctan(2 * np.tan(slip))
        return _clip(steering, -self.max_steering, self.max_steering)

    # ------------------------------------------------------------------ dynamics
    def _integrate(self, acceleration, steering, dt: float, moving: np.ndarray | None) -> None:
        """Vehicle.step (bicycle model, impacts, lane) of every row, IDMVehicle.step's timer of
        the traffic; with `moving` (a row mask), the other rows stay as they are."""
        v = self.v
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
        step = dt if moving is None else np.where(moving, dt, 0.0)
        beta = np.arctan(1 / 2 * np.tan(steering))
        course = self.h + beta
        self.x += v * np.cos(course) * step
        self.y += v * np.sin(course) * step
        if self._any_pending:
            hit = self.pending.nonzero()[0]
            if moving is not None:
                hit = hit[moving[hit]]
            self.x[hit] += self.ix[hit]
            self.y[hit] += self.iy[hit]
        self.h += v * np.sin(beta) / self._half_length * step
        self.v += acceleration * step
        self.timer += step
        self.lane = np.abs(self.y[:, None] - self.lane_y).argmin(axis=1)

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

    def _pair_index(self) -> tuple:
        """Pairs (i < j) of rows of the same lap, in list order."""
        key = (len(self.x), self.lap.tobytes())
        if key not in self._pairs:
            if len(self._pairs) > 64:
                self._pairs.clear()
            i, j = np.triu_indices(len(self.x), 1)
            same = self.lap[i] == self.lap[j]
            i, j = i[same], j[same]
            self._pairs[key] = (i, j, i.tolist(), j.tolist())
        return self._pairs[key]

    def _collide(self, dt: float, active: np.ndarray) -> dict[int, list[int]]:
        """Road.step's pairwise handle_collisions in the active laps; the crashed traffic rows
        per lap (the egos' crashes go to `ego_crashed`).

        Pairs come in list order (i < j). A vectorised |dx| bound leaves a few pairs; each then
        gets highway-env's circle pre-check (with the first vehicle's speed, as highway-env's),
        and a cheap exact exclusion: the first vehicle's lateral axis is one of the separating-
        axis test's own, so a pair it separates with room to spare neither intersects nor will.
        That removes cars side by side in adjacent lanes, nearly all that is left; the rest
        (a pair near contact, about one step in a hundred) goes to highway-env's own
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
        i, j, il, jl = self._pair_index()
        x = self.x
        reach = self._max_diag + float(np.abs(self.v).max()) * dt
        near = np.abs(x[j] - x[i]) <= reach
        if not active.all():
            near &= active[self.lap[i]]
        near = near.nonzero()[0].tolist()
        xs, ys, hs, vs, _ = self._row_lists()
        diag, length, width = self._diag_list, self._length_list, self._width_list
        for p in near:
            a, b = il[p], jl[p]
            dx, dy = xs[b] - xs[a], ys[b] - ys[a]
            if self.box and a < laps:  # the published code's box, no physics of a contact
                if abs(dx) < BOX_M[0] and abs(dy) < BOX_M[1]:
                    self.ego_crashed[a] = True
                    if b not in crashed:
                        crashed.append(b)
                continue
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
