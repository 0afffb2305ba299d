"""FastTraffic against highway-env itself: same IDM/MOBIL decisions, same laps, same collisions.

Every reference here is real highway-env: `IDMVehicle.act()` on hand-built scenes, and the
stock core (`HighwayEnvTraffic`, i.e. `Road.act()`/`Road.step()`) on the same seeds.

What the two cores share, an equivalence test cannot check: where traffic is placed at the start
(`TrafficCore._initial_slots`) and where a recycled vehicle re-enters (`TrafficCore._respawn_slot`)
are one base-class method on both sides, and the resolution of a step (which crashed vehicles
pair up, where the pair is reported, that the crashed and the out-of-window vehicles are
recycled) is the same rule written twice (`HighwayEnvTraffic.step` and `FastTraffic._resolve`,
in the same order with the same RNG draws). A mistake there would be the same mistake on both
sides. The tests after the equivalence tests check those parts on their own, against rules
computed here from `TrafficParams` and the scene's geometry.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle

import lcbench  # noqa: F401  (registers the environment)
from lcbench.env import LaneChangeEnv
from lcbench.env.fast_traffic import FastTraffic
from lcbench.env.traffic import HighwayEnvTraffic, TrafficParams

DT = 1.0 / 15
SPEED_LIMIT = 22.352
PARAMS = TrafficParams(
    lanes_count=3,
    lane_width=4.0,
    vehicles_count=30,
    window=(-150.0, 350.0),
    speed_range=(13.0, 21.0),
)


def make_road(seed: int = 0) -> Road:
    network = RoadNetwork.straight_road_network(lanes=3, length=20000.0, speed_limit=SPEED_LIMIT)
    return Road(network=network, np_random=np.random.RandomState(seed))


def make_ego(road: Road, x: float = 200.0, lane: int = 1, speed: float = 20.0, target=None):
    """A plain highway-env ControlledVehicle: keeps its lane at its target speed."""
    lane_index = ("0", "1", lane)
    return ControlledVehicle(
        road,
        road.network.get_lane(lane_index).position(x, 0.0),
        speed=speed,
        target_lane_index=lane_index,
        target_speed=speed if target is None else target,
    )


def start(core_cls, seed: int, rng_seed: int | None = None, params=PARAMS, **ego):
    """A core on a fresh road with its own ego (the env's speed rule), populated."""
    road = make_road(seed)
    core = core_cls(road, params, np.random.default_rng(seed if rng_seed is None else rng_seed))
    core.populate(core_ego(core, **ego))
    return core


def core_ego(core, x=200.0, lane=1, speed=20.0, target=None, follow=20.0):
    """The core's ego (`make_ego`): cruises at `target` (its speed by default), brakes within
    `follow` m behind a slower car (0: never, until contact)."""
    return core.make_ego(
        ("0", "1", lane),
        x,
        speed,
        cruise_speed=speed if target is None else target,
        acceleration=5.0,
        follow_distance=follow,
        lane_width=4.0,
        lanes_count=3,
        leader=core.leader,
        dt=DT,
    )


def random_scene(seed: int, count: int = 24):
    """An ego and IDM vehicles packed on 3 lanes, some mid lane-change, some timers due."""
    rng = np.random.default_rng(seed)
    road = make_road(seed)
    ego_lane = int(rng.integers(3))
    ego = make_ego(road, x=150.0, lane=ego_lane, speed=float(rng.uniform(5, 25)))
    ego.position[1] += float(rng.uniform(-1.5, 1.5))
    if rng.random() < 0.5:  # the ego changing lane takes part in the abort rule
        ego.target_lane_index = ("0", "1", int(np.clip(ego_lane + rng.choice([-1, 1]), 0, 2)))
    ego.heading = float(rng.uniform(-0.1, 0.1))
    ego.on_state_update()
    vehicles = []
    for _ in range(count):
        lane = int(rng.integers(3))
        y = lane * 4.0
        target = lane
        if rng.random() < 0.35:  # mid lane-change towards a neighbour lane
            target = int(np.clip(lane + rng.choice([-1, 1]), 0, 2))
            y += (target - lane) * float(rng.uniform(0.0, 2.6))
        vehicle = IDMVehicle(
            road,
            [float(rng.uniform(60.0, 260.0)), y],
            heading=float(rng.uniform(-0.15, 0.15)),
            speed=float(rng.choice([rng.uniform(0.0, 1.2), rng.uniform(0.0, 30.0)])),
            target_lane_index=("0", "1", target),
            target_speed=float(rng.uniform(10.0, 30.0)),
            timer=float(rng.choice([rng.uniform(0.0, 0.9), rng.uniform(1.01, 2.0)])),
        )
        if rng.random() < 0.3:
            vehicle.randomize_behavior()
        vehicles.append(vehicle)
    road.vehicles = [ego] + vehicles
    return road, ego, vehicles


def decide_like_idm_vehicles(seeds) -> dict[str, int]:
    """The fast core's decisions on random scenes against highway-env's own IDM/MOBIL (the
    same targets, timers, accelerations and steering); how often each rule fired."""
    counts = {"changes": 0, "aborts": 0, "clipped": 0, "mid_change": 0}
    for seed in seeds:
        road, ego, vehicles = random_scene(seed)
        fast = FastTraffic(make_road(), PARAMS, np.random.default_rng(0))  # its own road
        fast.load_vehicles(ego, vehicles)
        before = [v.target_lane_index[2] for v in vehicles]
        rows = fast.core.lap_rows(0)
        acceleration = fast.core.decide()
        steering = fast.core._steering(rows, fast.core.tlane[rows])
        road.act()  # highway-env's own IDM/MOBIL, in list order, the ego first
        for k, vehicle in enumerate(vehicles):
            expected_target = vehicle.target_lane_index[2]
            assert fast.core.tlane[rows[k]] == expected_target, (seed, k)
            assert acceleration[k] == pytest.approx(vehicle.action["acceleration"], abs=1e-9)
            assert steering[k] == pytest.approx(vehicle.action["steering"], abs=1e-9)
            assert fast.core.timer[rows[k]] == pytest.approx(vehicle.timer, abs=1e-12)
            counts["changes"] += before[k] == vehicle.lane_index[2] != expected_target
            counts["aborts"] += before[k] != vehicle.lane_index[2] == expected_target
            counts["mid_change"] += vehicle.lane_index[2] != expected_target
            counts["clipped"] += abs(vehicle.action["acceleration"]) == IDMVehicle.ACC_MAX
    return counts


def test_decisions_match_idm_vehicle_act_on_random_scenes():
    counts = decide_like_idm_vehicles(range(150))
    # The scenes exercise every rule: MOBIL changes, aborts, the ACC_MAX clip, both lanes' IDM.
    assert counts["changes"] > 20 and counts["aborts"] > 5
    assert counts["clipped"] > 20 and counts["mid_change"] > 300


def test_polite_mobil_matches_idm_vehicle_act(monkeypatch):
    """highway-env's politeness is 0, so MOBIL's followers' term never counts in a run; with
    it set, the fast core weighs the old and new followers as IDMVehicle does."""
    monkeypatch.setattr(IDMVehicle, "POLITENESS", 0.5)
    polite = decide_like_idm_vehicles(range(60))
    monkeypatch.setattr(IDMVehicle, "POLITENESS", 0.0)
    selfish = decide_like_idm_vehicles(range(60))
    assert polite["changes"] > 5 and polite["changes"] != selfish["changes"]


def _core_pair(seed: int, ego_speed: float = 20.0):
    return [start(cls, seed, speed=ego_speed) for cls in (HighwayEnvTraffic, FastTraffic)]


def test_same_lap_as_the_stock_core_for_the_same_seed():
    """Stock and fast cores step the same populated traffic identically. Shared, so not checked
    by this comparison: the initial placement and the respawn slots (base-class code on both
    sides) and the recycling rule (written the same in both); see the tests of the shared parts
    below."""
    stock, fast = _core_pair(seed=3)
    for step in range(450):
        stock_events = stock.step(DT)
        fast_events = fast.step(DT)
        assert fast_events.ego_collisions == stock_events.ego_collisions, step
        assert len(fast_events.traffic_collision_x) == len(stock_events.traffic_collision_x)
        a, b = stock.snapshot(), fast.snapshot()
        assert len(a.x) == len(b.x), step
        np.testing.assert_allclose(b.x, a.x, atol=1e-6)
        np.testing.assert_allclose(b.y, a.y, atol=1e-6)
        np.testing.assert_allclose(b.speed, a.speed, atol=1e-6)
        np.testing.assert_array_equal(b.lane, a.lane)
    assert fast.ego.position[0] == pytest.approx(stock.ego.position[0], abs=1e-9)
    assert fast.spawned > 1 + PARAMS.vehicles_count + 5  # recycling took place, in step


def test_same_seed_gives_the_same_lap_twice():
    laps = []
    for _ in range(2):
        core = start(FastTraffic, 5, rng_seed=11, speed=24.0)
        for _ in range(600):
            core.step(DT)
        snap = core.snapshot()
        laps.append((snap.x, snap.y, snap.speed, core.ego.position.copy()))
    for first, second in zip(*laps, strict=True):
        np.testing.assert_array_equal(first, second)


def _drive_until_collision(core_cls, scene, ego_kwargs, steps: int = 150):
    core = start(core_cls, 0, follow=0.0, **ego_kwargs)  # an ego that does not brake
    core.place(scene)
    hits = []
    for step in range(steps):
        events = core.step(DT)
        if events.ego_collisions:
            hits.append((step, events.ego_collisions))
    return hits


@pytest.mark.parametrize(
    ("scene", "ego_kwargs"),
    [
        # Rear-ending a slow car in the ego's lane.
        ([(240.0, 1, 2.0, 2.0)], {"speed": 25.0}),
        # Two slow cars ahead, one in the lane the ego heads for.
        ([(230.0, 1, 1.0, 1.0), (236.0, 2, 3.0, 3.0)], {"speed": 20.0}),
    ],
)
def test_ego_collision_is_seen_at_the_step_it_happens(scene, ego_kwargs):
    """Same collision step on both cores. The contact test is highway-env's polygon test on
    both sides (`Road.step` there, `are_polygons_intersecting` here) and the respawn of the hit
    vehicle is base-class code, so this compares the dynamics up to the contact, not the
    contact rule itself (checked on its own in the collision-report test below)."""
    stock = _drive_until_collision(HighwayEnvTraffic, scene, ego_kwargs)
    fast = _drive_until_collision(FastTraffic, scene, ego_kwargs)
    assert stock, "the scene must make the ego crash"
    assert fast == stock


def test_ego_changing_lane_into_a_car_alongside_collides_at_the_same_step():
    """Same collision step on both cores; shares the contact test as the test above."""
    results = []
    for cls in (HighwayEnvTraffic, FastTraffic):
        core = start(cls, 0, speed=18.0, follow=0.0)
        core.place([(201.0, 2, 18.0, 18.0)])
        core.ego.target_lane_index = ("0", "1", 2)
        steps = [k for k in range(45) if core.step(DT).ego_collisions]
        results.append(steps)
    assert results[0] and results[1] == results[0]


def test_traffic_collisions_are_reported_like_the_stock_core():
    """Both cores report the same traffic collisions at the same x. The pairing and the
    midpoint rule are written the same on both sides (`HighwayEnvTraffic.step`,
    `FastTraffic._resolve`): `test_an_overlapping_pair_is_reported_once_at_its_midpoint`
    checks them against a hand-computed midpoint."""
    # A fast car closing on a stopped one: IDM cannot brake hard enough (ACC_MAX = 6).
    scene = [(260.0, 0, 30.0, 30.0), (272.0, 0, 0.0, 0.1), (300.0, 2, 15.0, 15.0)]
    reports = []
    for cls in (HighwayEnvTraffic, FastTraffic):
        core = start(cls, 0, speed=15.0)
        core.place(scene)
        reports.append([(k, e.traffic_collision_x) for k in range(60) if (e := core.step(DT))])
    stock = [(k, x) for k, x in reports[0] if x]
    fast = [(k, x) for k, x in reports[1] if x]
    assert stock, "the scene must make two traffic cars crash"
    assert [k for k, _ in fast] == [k for k, _ in stock]
    for (_, xs), (_, xf) in zip(stock, fast, strict=True):
        np.testing.assert_allclose(xf, xs, atol=1e-9)


def test_sync_render_puts_every_vehicle_where_the_arrays_have_it():
    core = start(FastTraffic, 2)
    road, ego = core.road, core.ego
    for _ in range(100):
        core.step(DT)
        core.sync_render()
    assert road.vehicles[0] is ego
    shown = road.vehicles[1:]
    assert len(shown) == core.count == PARAMS.vehicles_count
    snap = core.snapshot()
    np.testing.assert_array_equal([v.position[0] for v in shown], snap.x)
    np.testing.assert_array_equal([v.position[1] for v in shown], snap.y)
    np.testing.assert_array_equal([v.heading for v in shown], core.core.h[core.core.lap_rows(0)])
    np.testing.assert_array_equal([v.speed for v in shown], snap.speed)
    assert all(isinstance(v, IDMVehicle) for v in shown)


def test_leader_and_snapshot_agree_with_the_stock_core():
    """Same leaders on both cores; both snapshots take their lanes from `traffic.lane_of`."""
    stock, fast = _core_pair(seed=8)
    for _ in range(60):
        stock.step(DT)
        fast.step(DT)
    x = float(stock.ego.position[0])
    for lane in range(3):
        for offset in (-100.0, 0.0, 50.0):
            a, b = stock.leader(x + offset, lane), fast.leader(x + offset, lane)
            assert (a is None) == (b is None)
            if a is not None:
                assert b == pytest.approx(a, abs=1e-9)


# ---------------------------------------------------------------------------------------------
# The parts both cores share, checked on their own: expectations come from TrafficParams and the
# scene's geometry, not from the cores.

CORES = (HighwayEnvTraffic, FastTraffic)


def _placement_rules_hold(xs, lanes, params: TrafficParams, ego_x: float) -> None:
    """Every car inside the window, outside the start clearance, on a lane, at least
    `min_spawn_gap_m` from the others in its lane."""
    lo, hi = ego_x + params.window[0], ego_x + params.window[1]
    clear_lo, clear_hi = ego_x + params.start_clearance[0], ego_x + params.start_clearance[1]
    for x, lane in zip(xs, lanes, strict=True):
        assert lo <= x <= hi, (x, lo, hi)
        assert not clear_lo < x < clear_hi, (x, clear_lo, clear_hi)
        assert lane in range(params.lanes_count)
    for lane in range(params.lanes_count):
        gaps = np.diff(sorted(x for x, car_lane in zip(xs, lanes, strict=True) if car_lane == lane))
        assert np.all(gaps >= params.min_spawn_gap_m), (lane, gaps.min())


def _slot_rules_hold(slots, params: TrafficParams, ego_x: float) -> None:
    """The placement rules, and every desired speed in the speed range."""
    _placement_rules_hold([x for x, _, _ in slots], [lane for _, lane, _ in slots], params, ego_x)
    for _, _, desired in slots:
        assert params.speed_range[0] <= desired <= params.speed_range[1]


@pytest.mark.parametrize("core_cls", CORES)
def test_initial_slots_fill_the_window_by_the_rules(core_cls):
    ego_x = 200.0
    lo, hi = PARAMS.window
    clear_lo, clear_hi = PARAMS.start_clearance
    behind = ahead = 0
    for seed in range(20):
        core = core_cls(make_road(seed), PARAMS, np.random.default_rng(seed))
        slots = core._initial_slots(ego_x)
        assert len(slots) == PARAMS.vehicles_count  # 30 cars, room for ~90
        _slot_rules_hold(slots, PARAMS, ego_x)
        behind += sum(x < ego_x for x, _, _ in slots)
        ahead += sum(x > ego_x for x, _, _ in slots)
    # Uniform over the window minus the clearance: 70 m behind the ego, 320 m ahead of it.
    share_behind = (clear_lo - lo) / ((clear_lo - lo) + (hi - clear_hi))
    assert behind / (behind + ahead) == pytest.approx(share_behind, abs=0.06)


@pytest.mark.parametrize("core_cls", CORES)
def test_initial_slots_without_room_keep_the_rules_and_stop(core_cls):
    # Window (-50, 50) around the ego, clearance (-80, 30): only [30, 50] m ahead is allowed, a
    # 20 m stretch per lane, so at most 2 cars 12 m apart per lane, 6 in all, of the 30 asked.
    params = TrafficParams(
        lanes_count=3,
        lane_width=4.0,
        vehicles_count=30,
        window=(-50.0, 50.0),
        speed_range=(13.0, 21.0),
    )
    room_per_lane = int((50.0 - 30.0) // params.min_spawn_gap_m) + 1
    for seed in range(10):
        core = core_cls(make_road(seed), params, np.random.default_rng(seed))
        slots = core._initial_slots(200.0)
        assert 0 < len(slots) <= room_per_lane * params.lanes_count
        _slot_rules_hold(slots, params, 200.0)


@pytest.mark.parametrize("core_cls", CORES)
def test_populate_puts_the_traffic_on_the_initial_slots(core_cls):
    core = start(core_cls, 7)
    snap = core.snapshot()
    assert len(snap.x) == PARAMS.vehicles_count
    np.testing.assert_array_equal(snap.y % PARAMS.lane_width, 0.0)  # on the lane centres
    _placement_rules_hold(snap.x, snap.y / PARAMS.lane_width, PARAMS, 200.0)
    # Cars ahead start at their desired speed; none faster than the speed range allows.
    assert np.all(snap.speed[snap.x > 200.0] >= PARAMS.speed_range[0])
    assert np.all(snap.speed <= PARAMS.speed_range[1])


def _populated(core_cls, seed: int = 0):
    core = start(core_cls, seed)
    return core, float(core.ego.position[0])


def _wall(edge: float, lanes) -> list[tuple[float, int, float, float]]:
    """Stopped cars every 10 m over [edge - 45, edge + 15]: every x of the 30 m spawn band at
    `edge` is within 5 m of one of them, closer than the 12 m spawn gap."""
    return [(edge + dx, lane, 0.0, 0.0) for lane in lanes for dx in np.arange(-45.0, 16.0, 10.0)]


@pytest.mark.parametrize("core_cls", CORES)
@pytest.mark.parametrize("ahead", [True, False])
def test_respawn_slot_is_in_the_band_at_the_far_edge(core_cls, ahead):
    core, ego_x = _populated(core_cls)
    core.place([])  # an empty road: every lane has room
    edge = ego_x + (PARAMS.window[1] if ahead else PARAMS.window[0])
    band = (edge - PARAMS.spawn_band_m, edge) if ahead else (edge, edge + PARAMS.spawn_band_m)
    lanes = set()
    for _ in range(60):
        x, lane = core._respawn_slot(ego_x, ahead)
        assert band[0] <= x <= band[1], (x, band)
        lanes.add(lane)
    assert lanes == {0, 1, 2}


@pytest.mark.parametrize("core_cls", CORES)
def test_respawn_slot_keeps_the_spawn_gap(core_cls):
    core, ego_x = _populated(core_cls)
    edge = ego_x + PARAMS.window[1]
    parked = edge - 15.0  # lane 2: one car in the middle of the band
    core.place([*_wall(edge, lanes=(0, 1)), (parked, 2, 0.0, 0.0)])
    found = 0
    draws = 300
    for _ in range(draws):
        slot = core._respawn_slot(ego_x, ahead=True)
        if slot is None:
            continue
        found += 1
        x, lane = slot
        assert lane == 2 and abs(x - parked) >= PARAMS.min_spawn_gap_m, slot
    # An offset uniform over the 30 m band misses the parked car by 12 m on 6 m of it: 20%.
    free_share = 2 * (PARAMS.spawn_band_m / 2 - PARAMS.min_spawn_gap_m) / PARAMS.spawn_band_m
    assert found / draws == pytest.approx(free_share, abs=0.07)


@pytest.mark.parametrize("core_cls", CORES)
@pytest.mark.parametrize("ahead", [True, False])
def test_respawn_slot_is_none_when_every_lane_is_full_there(core_cls, ahead):
    core, ego_x = _populated(core_cls)
    edge = ego_x + (PARAMS.window[1] if ahead else PARAMS.window[0])
    core.place(_wall(edge if ahead else edge + PARAMS.spawn_band_m, lanes=(0, 1, 2)))
    assert all(core._respawn_slot(ego_x, ahead) is None for _ in range(50))


def _traffic_ids(core) -> tuple[list, list | None]:
    """Identities of the traffic vehicles (the row uids, or the objects' ids) in snapshot
    order, and the objects, which the caller keeps so that no id is reused meanwhile."""
    if isinstance(core, FastTraffic):
        return core.core.uid[core.core.lap_rows(0)].tolist(), None
    vehicles = list(core.traffic)
    return [id(v) for v in vehicles], vehicles


@pytest.mark.parametrize("core_cls", CORES)
def test_recycling_keeps_the_count_and_the_window_over_a_lap(core_cls):
    """A 1.5 km drive: after every step the traffic is inside the window around the ego, a car
    that left it re-enters in the spawn band at an edge, and the count is vehicles_count (a
    car waits off the road for at most a second when its respawn band is full)."""
    core, start = _populated(core_cls, seed=3)
    lo, hi = PARAMS.window
    band = PARAMS.spawn_band_m
    known, _kept = _traffic_ids(core)
    short_for = longest_short = full_steps = steps = entered = 0
    while core.ego.position[0] < start + 1500.0:
        core.step(DT)
        steps += 1
        ego_x = float(core.ego.position[0])
        rel = core.snapshot().x - ego_x
        assert rel.min() >= lo and rel.max() <= hi, steps
        ids, kept = _traffic_ids(core)
        before = set(known)
        new = [r for r, i in zip(rel, ids, strict=True) if i not in before]
        for r in new:  # entered this step, not moved yet: in the band at one edge
            assert hi - band <= r <= hi or lo <= r <= lo + band, r
        entered += len(new)
        known, _kept = ids, kept
        assert len(ids) <= PARAMS.vehicles_count
        short_for = short_for + 1 if len(ids) < PARAMS.vehicles_count else 0
        longest_short = max(longest_short, short_for)
        full_steps += len(ids) == PARAMS.vehicles_count
    assert entered > PARAMS.vehicles_count  # the lap recycled more cars than the window holds
    assert longest_short <= 15  # simulated steps (1 s), not wall time
    assert full_steps >= 0.95 * steps


@pytest.mark.parametrize("core_cls", CORES)
def test_an_overlapping_pair_is_reported_once_at_its_midpoint(core_cls):
    core, ego_x = _populated(core_cls)
    # Two stopped cars 3 m apart in lane 0 (5 m long: they overlap), a third one far from them.
    core.place([(270.0, 0, 0.0, 0.0), (273.0, 0, 0.0, 0.0), (320.0, 2, 15.0, 15.0)])
    events = core.step(DT)
    assert events.ego_collisions == 0
    assert events.traffic_collision_x == [pytest.approx((270.0 + 273.0) / 2, abs=0.1)]
    # Both crashed cars were ahead of the ego: they re-enter behind it, in the rear band.
    rel = np.sort(core.snapshot().x - float(core.ego.position[0]))
    assert len(rel) == 3
    lo = PARAMS.window[0]
    assert np.all((rel[:2] >= lo) & (rel[:2] <= lo + PARAMS.spawn_band_m)), rel
    # Two cars 20 m apart do not touch: no report.
    core.place([(270.0, 0, 0.0, 0.0), (290.0, 0, 0.0, 0.0)])
    assert core.step(DT).traffic_collision_x == []


def _env_run(core: str, decisions: int, density: float | None, render=False, world=None):
    config = {"traffic_core": core, "lap_length_m": 1500.0, **(world or {})}
    if density is not None:
        config["traffic_density"] = density
    env = LaneChangeEnv(config=config, render_mode="rgb_array" if render else None)
    observation, _ = env.reset(seed=4)
    rng = np.random.default_rng(4)
    trace = []
    for _ in range(decisions):
        observation, reward, terminated, truncated, info = env.step(int(rng.choice(3)))
        trace.append((copy.deepcopy(observation), reward, info))
        if truncated:
            break
    frame = env.render() if render else None
    return env, trace, frame


@pytest.mark.parametrize(
    ("density", "decisions"),
    [(None, 25), (0.0, 10), (50.0, 6)],  # the default; no traffic; full window (no room)
)
def test_env_with_fast_core_matches_the_stock_core(density, decisions):
    """The whole env on either core. Shared by both sides: the env itself (observation, reward,
    rule filter), the initial and respawn slots (base class) and the recycling rule; the
    crowded case's "no room" drops go through the shared `_respawn_slot` too."""
    _, stock, stock_frame = _env_run("highway_env", decisions, density, render=True)
    env, fast, frame = _env_run("fast", decisions, density, render=True)
    assert len(fast) == len(stock)
    for (obs_s, rew_s, info_s), (obs_f, rew_f, info_f) in zip(stock, fast, strict=True):
        np.testing.assert_allclose(obs_f["grid"], obs_s["grid"], atol=1e-6)
        np.testing.assert_allclose(obs_f["ego"], obs_s["ego"], atol=1e-6)
        assert rew_f == pytest.approx(rew_s, abs=1e-6)
        for key in ("collisions", "chain_collisions", "lane_changed", "lane", "rule_vetoed"):
            assert info_f[key] == info_s[key]
        assert info_f["distance_m"] == pytest.approx(info_s["distance_m"], abs=1e-6)
    # Rendering draws every vehicle where the simulation has it: the same picture, pixel for pixel.
    assert frame.ndim == 3
    np.testing.assert_array_equal(frame, stock_frame)
    assert len(env.road.vehicles) == env.traffic.count + 1
    if density == 50.0:  # crowded: the cores meet collisions and vehicles that find no room
        assert fast[-1][2]["episode_collisions"] > 0
        assert env.traffic.count < env.traffic.params.vehicles_count


def test_the_code_world_options_both_cores_have_agree():
    """The published code's speed rule, wrecks that stay and the gap rule (with the trajectory
    filter) on either core, in crowded traffic where cars crash and stay."""
    world = {
        "ego_speed_rule": "original_code",
        "struck_cars_stay": True,
        "rules": {"enabled": True, "check": "both"},
    }
    _, stock, _ = _env_run("highway_env", 30, 40.0, world=world)
    _, fast, _ = _env_run("fast", 30, 40.0, world=world)
    assert len(fast) == len(stock)
    for (obs_s, rew_s, info_s), (obs_f, rew_f, info_f) in zip(stock, fast, strict=True):
        np.testing.assert_allclose(obs_f["grid"], obs_s["grid"], atol=1e-6)
        assert rew_f == pytest.approx(rew_s, abs=1e-6)
        for key in ("collisions", "chain_collisions", "lane_changed", "lane", "rule_vetoed"):
            assert info_f[key] == info_s[key]
        assert info_f["distance_m"] == pytest.approx(info_s["distance_m"], abs=1e-6)
    assert sum(info["rule_vetoed"] for _, _, info in fast) > 0
