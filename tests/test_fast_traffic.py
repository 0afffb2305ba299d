"""FastTraffic against highway-env itself: same IDM/MOBIL decisions, same laps, same collisions.

Every reference here is real highway-env: `IDMVehicle.act()` on hand-built scenes, and the
stock core (`HighwayEnvTraffic`, i.e. `Road.act()`/`Road.step()`) on the same seeds.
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


def test_decisions_match_idm_vehicle_act_on_random_scenes():
    changes = aborts = clipped = mid_change = 0
    for seed in range(150):
        road, ego, vehicles = random_scene(seed)
        fast = FastTraffic(make_road(), PARAMS, np.random.default_rng(0))  # its own road
        fast.load_vehicles(ego, vehicles)
        before = [v.target_lane_index[2] for v in vehicles]
        acceleration, steering = fast.decide()
        road.act()  # highway-env's own IDM/MOBIL, in list order, the ego first
        for k, vehicle in enumerate(vehicles):
            expected_target = vehicle.target_lane_index[2]
            assert fast.tlane[k + 1] == expected_target, (seed, k)
            assert acceleration[k] == pytest.approx(vehicle.action["acceleration"], abs=1e-9)
            assert steering[k] == pytest.approx(vehicle.action["steering"], abs=1e-9)
            assert fast.timer[k + 1] == pytest.approx(vehicle.timer, abs=1e-12)
            changes += before[k] == vehicle.lane_index[2] != expected_target
            aborts += before[k] != vehicle.lane_index[2] == expected_target
            mid_change += vehicle.lane_index[2] != expected_target
            clipped += abs(vehicle.action["acceleration"]) == IDMVehicle.ACC_MAX
    # The scenes exercise every rule: MOBIL changes, aborts, the ACC_MAX clip, both lanes' IDM.
    assert changes > 20 and aborts > 5 and clipped > 20 and mid_change > 300


def _core_pair(seed: int, ego_speed: float = 20.0):
    cores = []
    for cls in (HighwayEnvTraffic, FastTraffic):
        road = make_road(seed)
        ego = make_ego(road, speed=ego_speed)
        core = cls(road, PARAMS, np.random.default_rng(seed))
        core.populate(ego)
        cores.append(core)
    return cores


def test_same_lap_as_the_stock_core_for_the_same_seed():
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
    assert fast.spawned > 1 + PARAMS.vehicles_count + 10  # recycling took place, in step


def test_same_seed_gives_the_same_lap_twice():
    laps = []
    for _ in range(2):
        road = make_road(5)
        core = FastTraffic(road, PARAMS, np.random.default_rng(11))
        core.populate(make_ego(road, speed=24.0))
        for _ in range(600):
            core.step(DT)
        snap = core.snapshot()
        laps.append((snap.x, snap.y, snap.speed, core.ego.position.copy()))
    for first, second in zip(*laps, strict=True):
        np.testing.assert_array_equal(first, second)


def _drive_until_collision(core_cls, scene, ego_kwargs, steps: int = 150):
    road = make_road(0)
    ego = make_ego(road, **ego_kwargs)
    core = core_cls(road, PARAMS, np.random.default_rng(0))
    core.populate(ego)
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
    stock = _drive_until_collision(HighwayEnvTraffic, scene, ego_kwargs)
    fast = _drive_until_collision(FastTraffic, scene, ego_kwargs)
    assert stock, "the scene must make the ego crash"
    assert fast == stock


def test_ego_changing_lane_into_a_car_alongside_collides_at_the_same_step():
    results = []
    for cls in (HighwayEnvTraffic, FastTraffic):
        road = make_road(0)
        ego = make_ego(road, speed=18.0)
        core = cls(road, PARAMS, np.random.default_rng(0))
        core.populate(ego)
        core.place([(201.0, 2, 18.0, 18.0)])
        ego.target_lane_index = ("0", "1", 2)
        steps = [k for k in range(45) if core.step(DT).ego_collisions]
        results.append(steps)
    assert results[0] and results[1] == results[0]


def test_traffic_collisions_are_reported_like_the_stock_core():
    # A fast car closing on a stopped one: IDM cannot brake hard enough (ACC_MAX = 6).
    scene = [(260.0, 0, 30.0, 30.0), (272.0, 0, 0.0, 0.1), (300.0, 2, 15.0, 15.0)]
    reports = []
    for cls in (HighwayEnvTraffic, FastTraffic):
        road = make_road(0)
        core = cls(road, PARAMS, np.random.default_rng(0))
        core.populate(make_ego(road, speed=15.0))
        core.place(scene)
        reports.append([(k, e.traffic_collision_x) for k in range(60) if (e := core.step(DT))])
    stock = [(k, x) for k, x in reports[0] if x]
    fast = [(k, x) for k, x in reports[1] if x]
    assert stock, "the scene must make two traffic cars crash"
    assert [k for k, _ in fast] == [k for k, _ in stock]
    for (_, xs), (_, xf) in zip(stock, fast, strict=True):
        np.testing.assert_allclose(xf, xs, atol=1e-9)


def test_sync_render_puts_every_vehicle_where_the_arrays_have_it():
    road = make_road(2)
    core = FastTraffic(road, PARAMS, np.random.default_rng(2))
    ego = make_ego(road)
    core.populate(ego)
    for _ in range(100):
        core.step(DT)
        core.sync_render()
    assert road.vehicles[0] is ego
    shown = road.vehicles[1:]
    assert len(shown) == core.count == PARAMS.vehicles_count
    snap = core.snapshot()
    np.testing.assert_array_equal([v.position[0] for v in shown], snap.x)
    np.testing.assert_array_equal([v.position[1] for v in shown], snap.y)
    np.testing.assert_array_equal([v.heading for v in shown], core.h[1:])
    np.testing.assert_array_equal([v.speed for v in shown], snap.speed)
    assert all(isinstance(v, IDMVehicle) for v in shown)


def test_leader_and_snapshot_agree_with_the_stock_core():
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


def _env_run(core: str, decisions: int, density: float | None, render: bool = False):
    config = {"traffic_core": core, "lap_length_m": 1500.0}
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


def test_bench_runs_and_prints_every_section():
    from pipelines.bench import load_config, run

    config = load_config(["fast_decisions=3", "stock_decisions=2", "highway_decisions=2"])
    lines: list[str] = []
    run(config, out=lines.append)
    text = "\n".join(lines)
    for part in ("traffic_core=fast", "traffic_core=highway_env", "highway-v0", "decisions/s"):
        assert part in text
    assert "Fast core over highway-v0" in text and "unfair" in text
