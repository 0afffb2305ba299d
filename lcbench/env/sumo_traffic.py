"""A second simulator as a traffic core: SUMO (through libsumo) drives the traffic.

`SumoTraffic` is a `TrafficCore` like the other two, so the observation, the reward, the rule
filter, the metrics and the rendering do not change; only the traffic model does. SUMO runs on
a network built with its own `netconvert` from the env's road (one straight edge, one SUMO lane
per lcbench lane, the same width and speed limit, as long as the lap needs), and its own models
decide what the traffic does: car following (`sumo_car_follow_model`: Krauss, SUMO's default,
or IDM, with the driver imperfection `sumo_sigma`) and lane changing (`sumo_lane_change_model`:
LC2013, SUMO's default, whose changes take `sumo_lane_change_duration_s` of continuous lateral
motion, or SL2015, the sublane model at `sumo_lateral_resolution_m`). Desired speeds, density,
the window around the ego, the initial placement and the recycling of cars that leave the
window are the base class's, drawn from the core's generator as on the other cores.

The ego stays lcbench's: an `EgoVehicle` (the same speed rule, lateral control and decision
timing) stepped by lcbench. Every step it acts on the traffic as it is, moves, and is then
mirrored into SUMO (`vehicle.moveToXY`, keepRoute 2: the exact position, lateral offset and
heading, never mapped onto a lane centre) before SUMO steps the traffic. SUMO plans its cars'
moves before it applies the mirrored position, so the traffic too reacts to the ego as it was
at the start of the step, as on the other cores; SUMO takes the ego's speed from how far it was
moved. The ego is a SUMO vehicle that SUMO never drives.

Collisions are SUMO's own (`simulation.getCollisions`, with `--collision.action warn` so that
SUMO only reports, and `--collision.mingap-factor 0`: only a real overlap counts, as
highway-env's polygon test). They map onto the contract as the other cores do: every traffic
car that touched the ego counts (`StepEvents.ego_collisions`, at least 1), every other colliding
pair of traffic cars is one entry at its midpoint x, and every car involved is removed and
re-enters at the far end of the window (SUMO itself never removes or stops the ego). With
`struck_cars_stay` the cars involved stay instead, as wrecks that brake to a stop as
highway-env's crashed cars do (deceleration = speed, no lane change; lcbench sets their speed
every step, SUMO's own limits off for them) until they leave the window, and a contact lasting
several steps counts once (the base class's rule); SUMO's cars behind a wreck brake for it with
their own car following.

Time: SUMO's clock counts whole milliseconds, and the env's step (1/15 s by default) is not one.
SUMO steps `round(dt, 3)` s, and every quantity with time in it is given to SUMO in its time
(speeds / s, accelerations / s², headways and durations x s, s = SUMO step / dt; the ego's speed
SUMO computes from its displacement comes out in SUMO's time by itself) and read back in the
env's, so SUMO's physics is the env's to the millisecond's rounding of its internal constants.

Seeding: `populate` draws SUMO's `--seed` from the core's generator, then the initial traffic,
then every respawn, so the same env seed gives the same lap (tested).

libsumo runs one simulation per process. A core that populates takes it over (closing the
previous one), and a core whose simulation was taken over or closed refuses to step with one
line. So one process drives one SUMO lap at a time: `lcbench.env.laps.make_laps` refuses
`traffic_core: sumo` with more than one lap per process. (SUMO's `traci` would give every lap
its own SUMO process, at a socket round trip per call; one lap per process keeps the cheap
in-process calls.) `close()` (the env's `close`) ends the simulation; so does an error inside
`populate` or `step`, before it propagates, and the interpreter's exit.

Only the traffic's state is read from SUMO each step, through one variable subscription per car
(position, speed, angle): SUMO only ever holds the cars of the window and the ego.
"""

from __future__ import annotations

import atexit
import contextlib
import hashlib
import io
import math
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from lcbench.env.traffic import StepEvents, TrafficCore, TrafficParams, TrafficSnapshot, lane_of

with contextlib.redirect_stdout(io.StringIO()):  # libsumo prints a pyarrow-version note
    import libsumo
from libsumo import constants as tc

EDGE = "road"
ROUTE = "road"
EGO = "ego"
TRAFFIC_TYPE = "traffic"
EGO_TYPE = "ego"
VARIABLES = (tc.VAR_POSITION, tc.VAR_SPEED, tc.VAR_ANGLE)
MIN_DESIRED_SPEED = 0.01  # SUMO's maxSpeed must be > 0: a parked car of a scene
# SUMO's defaults for a passenger car, in the env's time (m/s², s); lengths are highway-env's
ACCEL, DECEL, EMERGENCY_DECEL, TAU, MIN_GAP = 2.6, 4.5, 9.0, 1.0, 2.5
MAX_SPEED_LAT = 1.0  # SL2015's lateral speed, m/s


class SumoError(RuntimeError):
    """The SUMO simulation cannot be used (closed, taken over, or failed)."""


@dataclass(frozen=True)
class SumoOptions:
    """The env keys the SUMO core reads besides `TrafficParams` (EnvConfig's `sumo_*`)."""

    car_follow_model: str = "Krauss"
    lane_change_model: str = "LC2013"
    lane_change_duration_s: float = 1.5
    lateral_resolution_m: float = 0.8
    sigma: float = 0.5
    dt: float = 1.0 / 15

    @classmethod
    def from_env(cls, cfg) -> SumoOptions:
        return cls(
            car_follow_model=cfg.sumo_car_follow_model,
            lane_change_model=cfg.sumo_lane_change_model,
            lane_change_duration_s=float(cfg.sumo_lane_change_duration_s),
            lateral_resolution_m=float(cfg.sumo_lateral_resolution_m),
            sigma=float(cfg.sumo_sigma),
            dt=1.0 / cfg.simulation_frequency,
        )

    @property
    def step_length(self) -> float:
        """SUMO's step: the env's, rounded to SUMO's millisecond."""
        return max(round(self.dt * 1000), 1) / 1000

    @property
    def time_scale(self) -> float:
        """SUMO seconds per env second."""
        return self.step_length / self.dt


# --------------------------------------------------------------------------- files, per process
_files: dict[str, str] = {"dir": ""}


def _cache_dir() -> Path:
    """A temp dir for this process's network and vehicle-type files, removed at exit."""
    if not _files["dir"] or not os.path.isdir(_files["dir"]):
        _files["dir"] = tempfile.mkdtemp(prefix="lcbench-sumo-")
        atexit.register(_remove_dir, _files["dir"], os.getpid())
    return Path(_files["dir"])


def _remove_dir(path: str, owner: int) -> None:
    if os.getpid() == owner:  # not from a forked child
        shutil.rmtree(path, ignore_errors=True)


def _cached(kind: str, key: str, write) -> Path:
    """The file for `key` (written once per process by `write(path)`)."""
    path = _cache_dir() / f"{kind}-{hashlib.sha256(key.encode()).hexdigest()[:16]}.{kind}.xml"
    if not path.exists():
        tmp = path.with_name(path.name + ".part")
        write(tmp)
        tmp.replace(path)
    return path


def netconvert_binary() -> str:
    """The `netconvert` of the eclipse-sumo wheel."""
    import sumo

    return os.path.join(sumo.SUMO_HOME, "bin", "netconvert")


def build_network(lanes: int, width: float, x0: float, length: float, speed: float) -> Path:
    """A straight one-edge network along +x from x0, built by SUMO's netconvert; lanes spread
    around y = 0 (SUMO's lane i, counted from the right, at y = (i - (lanes - 1) / 2) width)."""
    key = f"{lanes} {width!r} {x0!r} {length!r} {speed!r}"

    def write(path: Path) -> None:
        stem = path.with_suffix("")
        nodes, edges = stem.with_suffix(".nod.xml"), stem.with_suffix(".edg.xml")
        nodes.write_text(
            f'<nodes>\n  <node id="start" x="{x0!r}" y="0"/>\n'
            f'  <node id="end" x="{x0 + length!r}" y="0"/>\n</nodes>\n'
        )
        edges.write_text(
            f'<edges>\n  <edge id="{EDGE}" from="start" to="end" numLanes="{lanes}"'
            f' speed="{speed!r}" width="{width!r}" spreadType="center"/>\n</edges>\n'
        )
        subprocess.run(
            [
                netconvert_binary(),
                "--node-files",
                str(nodes),
                "--edge-files",
                str(edges),
                "--output-file",
                str(path),
                "--offset.disable-normalization",
                "true",
                "--no-turnarounds",
                "true",
                "--precision",
                "6",
                "--no-warnings",
                "true",
            ],
            check=True,
            capture_output=True,
        )

    return _cached("net", key, write)


def _vehicle_types(options: SumoOptions, ego: Vehicle, ego_decel: float) -> Path:
    """The traffic's and the ego's vehicle types and the one route, in SUMO's time."""
    s = options.time_scale
    shape = f'length="{float(ego.LENGTH)!r}" width="{float(ego.WIDTH)!r}"'
    traffic = (
        f'<vType id="{TRAFFIC_TYPE}" {shape} minGap="{MIN_GAP!r}" accel="{ACCEL / s**2!r}"'
        f' decel="{DECEL / s**2!r}" emergencyDecel="{EMERGENCY_DECEL / s**2!r}"'
        f' tau="{TAU * s!r}" sigma="{options.sigma!r}" speedFactor="1" speedDev="0"'
        f' carFollowModel="{options.car_follow_model}"'
        f' laneChangeModel="{options.lane_change_model}" maxSpeedLat="{MAX_SPEED_LAT / s!r}"/>'
    )
    # SUMO never drives the ego; followers read its braking ability (the speed rule's rate)
    decel = ego_decel / s**2
    ego_type = (
        f'<vType id="{EGO_TYPE}" {shape} minGap="{MIN_GAP!r}" accel="{decel!r}"'
        f' decel="{decel!r}" emergencyDecel="{decel!r}" sigma="0" speedFactor="1"'
        f' speedDev="0"/>'
    )
    text = (
        f"<additional>\n  {traffic}\n  {ego_type}\n"
        f'  <route id="{ROUTE}" edges="{EDGE}"/>\n</additional>\n'
    )
    return _cached("add", text, lambda path: path.write_text(text))


# --------------------------------------------------------------------------- the simulation
_state: dict[str, SumoTraffic | None] = {"owner": None}


def active_core() -> SumoTraffic | None:
    """The core whose simulation libsumo runs in this process, if any."""
    return _state["owner"]


def _close_active() -> None:
    owner = _state["owner"]
    if owner is not None:
        owner.close()


atexit.register(_close_active)


class SumoTraffic(TrafficCore):
    """SUMO's traffic around lcbench's ego, in this process's libsumo simulation."""

    def __init__(
        self,
        road: Road,
        params: TrafficParams,
        rng: np.random.Generator,
        options: SumoOptions | None = None,
    ):
        super().__init__(road, params, rng)
        self.options = options or SumoOptions()
        self._read_road(road)
        self.closed = False
        self._ids: list[str] = []
        self._x: list[float] = []
        self._y: list[float] = []
        self._v: list[float] = []
        self._h: list[float] = []
        self._lane: list[int] = []
        self._snapshot: TrafficSnapshot | None = None
        self._next_id = 0
        self._missing = 0
        self._wrecks: set[str] = set()
        self._render: dict[str, IDMVehicle] = {}
        self.seed: int | None = None
        self.sumo_seconds = 0.0
        """Wall time spent in SUMO's own step (`simulationStep`) so far."""

    # ------------------------------------------------------------------ road and frames
    def _read_road(self, road: Road) -> None:
        """The env's road: one segment of straight parallel lanes along +x, lane k at
        y = k x width; anything else is refused."""
        graph = road.network.graph
        segments = [(a, b) for a in graph for b in graph[a]]
        if len(segments) != 1:
            raise ValueError("SumoTraffic needs a road of exactly one straight segment")
        self.segment = segments[0]
        lanes = graph[self.segment[0]][self.segment[1]]
        p = self.params
        first = lanes[0]
        for k, lane in enumerate(lanes):
            if not (
                isinstance(lane, StraightLane)
                and lane.direction[0] == 1.0
                and lane.direction[1] == 0.0
                and lane.start[0] == first.start[0]
                and lane.length == first.length
                and math.isclose(lane.start[1], k * p.lane_width)
                and math.isclose(lane.width, p.lane_width)
            ):
                raise ValueError("SumoTraffic needs straight lanes along +x, lane k at k x width")
        if len(lanes) != p.lanes_count:
            raise ValueError("SumoTraffic: the road's lanes and lanes_count differ")
        self.x0 = float(first.start[0])
        self.road_length = float(first.length)
        self.speed_limit = float(first.speed_limit)
        # SUMO's y of lcbench's y = 0 (lane 0, the leftmost, is SUMO's highest lane index)
        self.y_flip = (p.lanes_count - 1) * p.lane_width / 2

    def _sumo_lane(self, lane: int) -> int:
        return self.params.lanes_count - 1 - lane

    # ------------------------------------------------------------------ lifetime
    def _start(self, ego: Vehicle) -> None:
        """Take libsumo over for this core: close whatever ran, load this lap's network."""
        previous = _state["owner"]
        if previous is not None:
            previous.close()
        elif libsumo.isLoaded():  # somebody else's simulation in this process
            libsumo.close()
        o, p = self.options, self.params
        s = o.time_scale
        network = build_network(
            p.lanes_count, p.lane_width, self.x0, self.road_length, self.speed_limit / s
        )
        types = _vehicle_types(o, ego, getattr(ego, "accel_rate", DECEL))
        self.seed = int(self.rng.integers(2**31 - 1))
        args = [
            "sumo",
            "--net-file",
            str(network),
            "--additional-files",
            str(types),
            "--step-length",
            repr(o.step_length),
            "--seed",
            str(self.seed),
            "--no-step-log",
            "true",
            "--no-warnings",
            "true",
            "--duration-log.disable",
            "true",
            "--collision.action",
            "warn",
            "--collision.mingap-factor",
            "0",
            "--time-to-teleport",
            "-1",
            "--insertion-checks",
            "none",
        ]
        if o.lane_change_model == "SL2015":
            args += ["--lateral-resolution", repr(o.lateral_resolution_m)]
        else:
            args += ["--lanechange.duration", repr(o.lane_change_duration_s * s)]
        libsumo.start(args)
        _state["owner"] = self

    def close(self) -> None:
        """End this core's SUMO simulation (if it still runs it); idempotent."""
        self.closed = True
        if _state["owner"] is self:
            _state["owner"] = None
            if libsumo.isLoaded():
                libsumo.close()

    def _check_live(self) -> None:
        if self.closed or _state["owner"] is not self:
            raise SumoError(
                "traffic_core=sumo: this lap's SUMO simulation was closed or taken over by "
                "another env (libsumo runs one simulation per process); reset this env"
            )

    # ------------------------------------------------------------------ TrafficCore
    def populate(self, ego: Vehicle) -> None:
        self.ego = ego
        self.road.vehicles = [ego]
        try:
            self._start(ego)
            ego_x, ego_speed = float(ego.position[0]), float(ego.speed)
            s = self.options.time_scale
            lane = ego.target_lane_index[2]
            front = ego_x + ego.LENGTH / 2
            libsumo.vehicle.add(
                EGO,
                ROUTE,
                typeID=EGO_TYPE,
                departLane=str(self._sumo_lane(lane)),
                departPos=repr(front),
                departSpeed=repr(ego_speed / s),
            )
            libsumo.vehicle.moveTo(EGO, f"{EDGE}_{self._sumo_lane(lane)}", front)
            libsumo.vehicle.setSpeedMode(EGO, 0)
            libsumo.vehicle.setLaneChangeMode(EGO, 0)
            self._clear()
            self._forget_contacts()
            for x, lane, desired in self._initial_slots(ego_x):
                initial = desired if x > ego_x else min(desired, 0.5 * desired + ego_speed)
                self._add(x, lane, initial, desired)
        except BaseException:
            self.close()
            raise

    def place(self, vehicles: list[tuple[float, int, float, float]]) -> None:
        """Replace the traffic by (x, lane, speed, desired speed), and put SUMO's ego where
        lcbench's is, at its speed (a scene may have moved it)."""
        self._check_live()
        try:
            self._clear()
            self._forget_contacts()
            for x, lane, speed, desired in vehicles:
                self._add(x, lane, speed, desired)
            ego = self.ego
            lane = ego.target_lane_index[2]
            libsumo.vehicle.moveTo(
                EGO, f"{EDGE}_{self._sumo_lane(lane)}", float(ego.position[0]) + ego.LENGTH / 2
            )
            libsumo.vehicle.setPreviousSpeed(EGO, float(ego.speed) / self.options.time_scale)
        except BaseException:
            self.close()
            raise

    def step(self, dt: float) -> StepEvents:
        """The ego acts on the traffic as it is and moves; SUMO steps the traffic, which sees
        the ego as it was; then collisions are resolved and the window kept."""
        self._check_live()
        if not math.isclose(dt, self.options.dt):
            raise ValueError(f"SumoTraffic was started for steps of {self.options.dt} s, not {dt}")
        try:
            ego = self.ego
            ego.act()
            ego.step(dt)
            x, y, h = self._sumo_pose(ego.position, ego.heading, ego.LENGTH)
            libsumo.vehicle.moveToXY(EGO, "", -1, x, y, h, 2)
            self._brake_wrecks(dt)
            start = time.perf_counter()
            libsumo.simulationStep()
            self.sumo_seconds += time.perf_counter() - start
            self._read()
            return self._resolve(libsumo.simulation.getCollisions())
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ SUMO's vehicles
    def _sumo_pose(self, position, heading: float, length: float) -> tuple[float, float, float]:
        """SUMO's position (the front bumper's centre, y up) and navigational angle (degrees
        clockwise from north) of a vehicle with lcbench's centre position and heading."""
        half = length / 2
        front_x = float(position[0]) + half * math.cos(heading)
        front_y = float(position[1]) + half * math.sin(heading)
        return front_x, self.y_flip - front_y, 90.0 + math.degrees(heading)

    def _add(self, x: float, lane: int, speed: float, desired: float) -> None:
        """A SUMO car with its centre at x on lane's centre, on the road at once (moveTo)."""
        vid = f"t{self._next_id}"
        self._next_id += 1
        s = self.options.time_scale
        sumo_lane = self._sumo_lane(lane)
        front = x + Vehicle.LENGTH / 2
        libsumo.vehicle.add(
            vid,
            ROUTE,
            typeID=TRAFFIC_TYPE,
            departLane=str(sumo_lane),
            departPos=repr(front),
            departSpeed=repr(max(speed, 0.0) / s),
        )
        libsumo.vehicle.setMaxSpeed(vid, max(desired, MIN_DESIRED_SPEED) / s)
        libsumo.vehicle.moveTo(vid, f"{EDGE}_{sumo_lane}", front)
        libsumo.vehicle.subscribe(vid, VARIABLES)
        self._ids.append(vid)
        self._x.append(float(x))
        self._y.append(lane * self.params.lane_width)
        self._v.append(float(speed))
        self._h.append(0.0)
        self._lane.append(int(lane))
        self._snapshot = None

    def _remove(self, vid: str) -> float:
        """Take a car out of SUMO; its x."""
        self._wrecks.discard(vid)
        k = self._ids.index(vid)
        libsumo.vehicle.unsubscribe(vid)
        libsumo.vehicle.remove(vid)
        x = self._x[k]
        for values in (self._ids, self._x, self._y, self._v, self._h, self._lane):
            del values[k]
        self._snapshot = None
        return x

    def _clear(self) -> None:
        for vid in list(self._ids):
            self._remove(vid)

    def _read(self) -> None:
        """The traffic's state after SUMO's step, in lcbench's frame (centre, y down)."""
        results = libsumo.vehicle.getAllSubscriptionResults()
        s, flip = self.options.time_scale, self.y_flip
        width, lanes = self.params.lane_width, self.params.lanes_count
        half = Vehicle.LENGTH / 2
        gone = []
        for k, vid in enumerate(self._ids):
            state = results.get(vid)
            if state is None:  # SUMO dropped it (the road's end): it re-enters like a crash
                gone.append(vid)
                continue
            (front_x, front_y), angle = state[tc.VAR_POSITION], math.radians(state[tc.VAR_ANGLE])
            sin, cos = math.sin(angle), math.cos(angle)
            y = flip - (front_y - half * cos)
            self._x[k] = front_x - half * sin
            self._y[k] = y
            self._v[k] = state[tc.VAR_SPEED] * s
            self._h[k] = math.atan2(-cos, sin)
            self._lane[k] = min(max(math.floor(y / width + 0.5), 0), lanes - 1)
        for vid in gone:
            self._wrecks.discard(vid)
            k = self._ids.index(vid)
            for values in (self._ids, self._x, self._y, self._v, self._h, self._lane):
                del values[k]
            self._missing += 1
        self._snapshot = None

    # ------------------------------------------------------------------ collisions, the window
    def _resolve(self, collisions) -> StepEvents:
        """SUMO's collisions onto the contract (see the module's docstring), then recycling:
        the cars involved re-enter at the other end of the window (or, with
        `struck_cars_stay`, stay as wrecks), as on the other cores."""
        hits: list[str] = []
        pairs: list[tuple[str, str]] = []
        for collision in collisions:
            a, b = collision.collider, collision.victim
            if EGO in (a, b):
                other = b if a == EGO else a
                if other not in hits and other in self._ids:
                    hits.append(other)
            elif a in self._ids and b in self._ids:
                pairs.append((a, b))
        crashed = list(hits)
        reported: dict[frozenset[str], float] = {}
        for a, b in pairs:
            crashed += [v for v in (a, b) if v not in crashed]
            pair = frozenset((a, b))
            if a in hits or b in hits or pair in reported:
                continue
            xa, xb = self._x[self._ids.index(a)], self._x[self._ids.index(b)]
            reported[pair] = (xa + xb) / 2
        events = self._events(bool(hits), set(hits), reported)
        if self.params.struck_cars_stay:
            for vid in crashed:
                self._wreck(vid)
        else:
            ego_x = float(self.ego.position[0])
            for vid in crashed:
                self._recycle(vid, ahead=self._x[self._ids.index(vid)] < ego_x)
        self._recycle_out_of_window()
        return events

    def _wreck(self, vid: str) -> None:
        """A struck car: SUMO no longer drives it (lcbench brakes it, it keeps its lane)."""
        if vid not in self._wrecks:
            self._wrecks.add(vid)
            libsumo.vehicle.setSpeedMode(vid, 0)
            libsumo.vehicle.setLaneChangeMode(vid, 0)

    def _brake_wrecks(self, dt: float) -> None:
        """highway-env's crashed car over one step: acceleration = -speed."""
        s = self.options.time_scale
        for vid in self._wrecks:
            v = self._v[self._ids.index(vid)]
            libsumo.vehicle.setSpeed(vid, max(v - v * dt, 0.0) / s)

    def _recycle_out_of_window(self) -> None:
        while self._missing and self._spawn(ahead=bool(self.rng.integers(2))):
            self._missing -= 1
        if not self._ids:
            return
        ego_x = float(self.ego.position[0])
        lo, hi = ego_x + self.params.window[0], ego_x + self.params.window[1]
        if min(self._x) >= lo and max(self._x) <= hi:
            return
        out = [(vid, x) for vid, x in zip(self._ids, self._x, strict=True) if x < lo or x > hi]
        for vid, x in out:
            self._recycle(vid, ahead=x < lo)

    def _recycle(self, vid: str, ahead: bool) -> None:
        """Move a car to the other end of the window, or drop it if there is no room now."""
        self._remove(vid)
        if not self._spawn(ahead):
            self._missing += 1

    def _spawn(self, ahead: bool) -> bool:
        slot = self._respawn_slot(float(self.ego.position[0]), ahead)
        if slot is None:
            return False
        x, lane = slot
        desired = float(self.rng.uniform(*self.params.speed_range))
        self._add(x, lane, desired, desired)
        return True

    # ------------------------------------------------------------------ views
    @property
    def count(self) -> int:
        """Traffic cars on the road."""
        return len(self._ids)

    @property
    def spawned(self) -> int:
        """Traffic cars created so far (respawns add to it)."""
        return self._next_id

    def snapshot(self) -> TrafficSnapshot:
        if self._snapshot is None:
            y = np.array(self._y, dtype=float)
            self._snapshot = TrafficSnapshot(
                x=np.array(self._x, dtype=float),
                y=y,
                speed=np.array(self._v, dtype=float),
                lane=lane_of(y, self.params.lane_width, self.params.lanes_count),
                length=np.full(len(y), float(Vehicle.LENGTH)),
            )
        return self._snapshot

    def leader(self, x: float, lane: int) -> tuple[float, float] | None:
        best = None
        for xv, lv, vv in zip(self._x, self._lane, self._v, strict=True):
            dx = xv - x
            if dx > 0 and lv == lane and (best is None or dx < best[0]):
                best = (dx, vv)
        return best

    def sync_render(self) -> None:
        """Put one highway-env IDMVehicle per SUMO car on the road, where SUMO has it (only
        drawn, never stepped; kept per car between renders)."""
        vehicles: list[Vehicle] = [self.ego]
        alive = {}
        record = self.road.record_history
        for k, vid in enumerate(self._ids):
            lane_index = (*self.segment, self._lane[k])
            vehicle = self._render.get(vid)
            if vehicle is None:
                vehicle = IDMVehicle(
                    self.road,
                    [self._x[k], self._y[k]],
                    heading=self._h[k],
                    speed=self._v[k],
                    target_lane_index=lane_index,
                )
            vehicle.position = np.array([self._x[k], self._y[k]])
            vehicle.heading = self._h[k]
            vehicle.speed = self._v[k]
            vehicle.lane_index = lane_index
            vehicle.lane = self.road.network.get_lane(lane_index)
            if record:  # show_trajectories: one trail point per render
                vehicle.history.appendleft(Vehicle.create_from(vehicle))
            alive[vid] = vehicle
            vehicles.append(vehicle)
        self._render = alive
        self.road.vehicles = vehicles


def sumo_version() -> str:
    """The SUMO that libsumo runs (e.g. '1.28.0')."""
    from importlib import metadata

    return metadata.version("libsumo")
