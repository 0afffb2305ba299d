"""The SUMO traffic core (lcbench/env/sumo_traffic.py) on real SUMO through libsumo: a full lap
with traffic around the ego, the env checkers, the mirrored ego, collisions mapped onto the
contract, the rule filter, seeding, SUMO's options, and a simulation that is always closed."""

from __future__ import annotations

import math
import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lcbench  # noqa: F401  (registers the environment)
from lcbench.env import ENV_ID, ConfigError, EnvConfig, LaneChangeEnv
from lcbench.env import sumo_traffic as st
from lcbench.env.ego import MPH
from lcbench.env.laps import LoopedLaps, make_laps
from lcbench.env.traffic import lane_of

libsumo = st.libsumo  # imported by lcbench quietly (libsumo prints a note on pyarrow)
SUMO = {"traffic_core": "sumo"}
SHORT = {**SUMO, "lap_length_m": 400.0}
DT = 1.0 / 15


@pytest.fixture(autouse=True)
def _no_simulation_left():
    """Every test starts and ends with no SUMO simulation in this process."""
    st._close_active()
    yield
    st._close_active()
    assert not libsumo.isLoaded()


def make(**config) -> LaneChangeEnv:
    return LaneChangeEnv(config={**SHORT, **config})


def scene(env: LaneChangeEnv, ego_lane: int, ego_speed: float, cars) -> None:
    """The ego at (x=200, lane, speed), SUMO cars at (dx, lane, speed m/s = desired speed)."""
    ego = env.vehicle
    ego.position = np.array([200.0, ego_lane * env.params.lane_width])
    ego.heading = 0.0
    ego.speed = ego_speed
    ego.target_lane_index = ("0", "1", ego_lane)
    ego.on_state_update()
    env.traffic.place([(200.0 + dx, lane, speed, speed) for dx, lane, speed in cars])
    env.observation_type.observe()


def sumo_lane_x(vid: str) -> tuple[int, float]:
    """A SUMO car's lcbench lane and centre x, from SUMO's own lane index and lane position."""
    return 2 - libsumo.vehicle.getLaneIndex(vid), libsumo.vehicle.getLanePosition(vid) - 2.5


# --------------------------------------------------------------------------- a lap
def test_a_full_lap_has_sumo_traffic_around_the_ego_all_lap_long():
    env = LaneChangeEnv(config=SUMO)
    env.reset(seed=3)
    core = env.traffic
    assert isinstance(core, st.SumoTraffic) and st.active_core() is core
    wanted = core.params.vehicles_count
    rng = np.random.default_rng(3)
    done, decisions, short, lanes_seen, off_centre, near = False, 0, 0, set(), 0, []
    while not done:
        _, _, terminated, truncated, info = env.step(int(rng.choice(3, p=[0.8, 0.1, 0.1])))
        done = terminated or truncated
        decisions += 1
        snap = core.snapshot()
        rel = snap.x - env.vehicle.position[0]
        assert rel.min() >= core.params.window[0] and rel.max() <= core.params.window[1]
        near.append(int((np.abs(rel) < 150.0).sum()))
        short += len(snap.x) < wanted
        lanes_seen |= set(snap.lane.tolist())
        off_centre += int((np.abs(snap.y - snap.lane * 4.0) > 0.5).any())  # mid lane change
        # the snapshot is what SUMO simulates: its lane index and lane position, car by car
        assert len(core._ids) == len(snap.x) == len(libsumo.vehicle.getIDList()) - 1
        for k, vid in enumerate(core._ids):
            lane, x = sumo_lane_x(vid)
            assert x == pytest.approx(snap.x[k], abs=0.05)
    assert info["distance_m"] >= 6946.0 and truncated
    assert min(near) >= 3 and np.mean(near) >= 7  # the fast core: 3 and 8.6 on this lap
    assert short <= 0.02 * decisions  # a car waits off the road now and then, never for long
    assert lanes_seen == {0, 1, 2} and off_centre > 10  # SUMO's cars change lanes, smoothly
    assert core.spawned > 2 * wanted  # recycled around the ego all lap long
    assert 0.0 < core.sumo_seconds
    env.close()
    assert not libsumo.isLoaded()


def test_gymnasium_check_env_passes():
    env = gym.make(ENV_ID, config=SHORT)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_torchrl_gym_wrapper_passes_check_env_specs():
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv(ENV_ID, config=SHORT)
    check_env_specs(env, seed=0)
    env.close()


def test_rgb_array_rendering_draws_the_cars_where_sumo_has_them(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = LaneChangeEnv(config={**SHORT, "show_trajectories": True}, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0
    shown, snap = env.road.vehicles, env.traffic.snapshot()
    assert shown[0] is env.vehicle and len(shown) == len(snap.x) + 1
    np.testing.assert_array_equal([v.position[0] for v in shown[1:]], snap.x)
    np.testing.assert_array_equal([v.position[1] for v in shown[1:]], snap.y)
    env.close()


# --------------------------------------------------------------------------- the mirrored ego
def test_the_ego_is_lcbench_s_and_sumo_has_it_where_lcbench_does():
    env = make(traffic_density=0.0)
    env.reset(seed=0)
    ego = env.vehicle
    assert type(ego).__name__ == "EgoVehicle"  # lcbench's ego, not a SUMO car
    env.step(1)  # a lane change: lateral offsets and a heading on the way
    for _ in range(20):
        before = libsumo.vehicle.getPosition(st.EGO)
        env.traffic.step(DT)
        front_x, front_y = libsumo.vehicle.getPosition(st.EGO)
        half = ego.LENGTH / 2
        assert front_x == pytest.approx(ego.position[0] + half * math.cos(ego.heading), abs=1e-6)
        assert front_y == pytest.approx(4.0 - ego.position[1] - half * math.sin(ego.heading))
        # SUMO takes the ego's speed from how far it moved, in the env's time once scaled
        speed = libsumo.vehicle.getSpeed(st.EGO) * env.traffic.options.time_scale
        moved = math.dist(before, (front_x, front_y))
        assert speed == pytest.approx(moved / DT, rel=5e-4)  # unscaled: 0.5% off
    env.close()


def test_sumo_traffic_brakes_for_the_mirrored_ego():
    """A SUMO car closing fast on the slow ego in its lane brakes behind it (SUMO sees it): a
    car that did not would drive into it. (Told not to change lanes, or it overtakes.)"""
    env = make(ego_target_speed_mph=8.0 / MPH)
    env.reset(seed=0)
    scene(env, 1, 8.0, cars=[(-40.0, 1, 20.0)])
    libsumo.vehicle.setLaneChangeMode(env.traffic._ids[0], 0)
    collisions, closest = 0, np.inf
    for _ in range(150):
        collisions += env.traffic.step(DT).ego_collisions
        snap = env.traffic.snapshot()
        closest = min(closest, float(env.vehicle.position[0] - snap.x[0]))
    assert collisions == 0 and 7.5 < closest < 25.0  # a bumper gap of 2.5 m at least
    assert env.traffic.snapshot().speed[0] == pytest.approx(8.0, abs=0.5)
    env.close()


def test_sumo_runs_in_the_env_s_time():
    """SUMO steps whole milliseconds (67 ms for 1/15 s): speeds and accelerations are given to
    it in its time, so a free car covers its speed x dt per env step, not 0.5% more."""
    env = make(traffic_density=0.0, sumo_sigma=0.0)
    env.reset(seed=0)
    assert libsumo.simulation.getDeltaT() == pytest.approx(0.067)
    scene(env, 0, 20.0, cars=[(100.0, 2, 15.0)])
    x0 = env.traffic.snapshot().x[0]
    for _ in range(150):
        env.traffic.step(DT)
    snap = env.traffic.snapshot()
    assert snap.speed[0] == pytest.approx(15.0, abs=1e-9)
    assert snap.x[0] - x0 == pytest.approx(150 * 15.0 * DT, abs=1e-6)
    env.close()


# --------------------------------------------------------------------------- collisions, filter
def test_a_lane_change_into_a_sumo_car_alongside_is_a_collision():
    env = make()
    env.reset(seed=0)
    scene(env, 1, 20.0, cars=[(40.0, 1, 15.0), (2.0, 0, 20.0)])
    _, reward, terminated, truncated, info = env.step(2)
    assert info["lane_changed"] and info["collisions"] == 1 and info["episode_collisions"] == 1
    assert reward == -10.0 and not terminated and not truncated
    # the struck car was removed and re-entered behind the ego (it was ahead of it)
    snap = env.traffic.snapshot()
    assert len(snap.x) == 2
    assert np.sort(snap.x - env.vehicle.position[0])[0] < -100.0
    _, _, _, _, info = env.step(0)
    assert info["collisions"] == 0
    env.close()


def test_with_struck_cars_staying_the_struck_car_brakes_to_a_stop_in_its_lane_counted_once():
    env = make(struck_cars_stay=True)
    env.reset(seed=0)
    scene(env, 1, 20.0, cars=[(40.0, 1, 15.0), (2.0, 0, 20.0)])
    spawned = env.traffic.spawned
    _, _, _, _, info = env.step(2)  # one decision, ~1 s of steps: the change into the car
    assert info["lane_changed"] and info["collisions"] == 1
    assert env.traffic.spawned == spawned  # nothing re-entered: the struck car is still there
    snap = env.traffic.snapshot()
    struck = int(np.argmin(snap.lane))
    assert snap.lane[struck] == 0 and abs(snap.x[struck] - env.vehicle.position[0]) < 30.0
    assert 0.0 < snap.speed[struck] < 20.0 * (1 - DT) ** 10  # braking since the contact
    speeds = [snap.speed[struck]]
    for _ in range(5):  # highway-env's crashed car, step by step: v <- v - v * dt
        env.traffic.step(DT)
        speeds.append(env.traffic.snapshot().speed[struck])
    np.testing.assert_allclose(speeds[1:], np.array(speeds[:-1]) * (1 - DT), rtol=1e-3)
    while env.traffic.spawned == spawned:  # until the wreck, left behind, leaves the window
        _, _, terminated, truncated, info = env.step(0)
        assert info["collisions"] == 0 and not (terminated or truncated)
        snap = env.traffic.snapshot()
        if env.traffic.spawned == spawned:
            assert snap.lane[struck] == 0 and snap.speed[struck] < speeds[-1] + 1e-9
    assert info["episode_collisions"] == 1
    env.close()


def test_the_rule_filter_vetoes_that_change():
    env = make(rules={"enabled": True})
    env.reset(seed=0)
    scene(env, 1, 20.0, cars=[(40.0, 1, 15.0), (2.0, 0, 20.0)])
    _, _, _, _, info = env.step(2)
    assert info["rule_vetoed"] and not info["lane_changed"] and info["lane"] == 1
    assert info["collisions"] == 0
    env.close()


def test_a_rear_end_collision_ends_the_episode_when_asked():
    env = make(ego_follow_distance_m=0.0, collision_terminates=True)
    env.reset(seed=0)
    scene(env, 1, 22.0, cars=[(12.0, 1, 0.5)])
    _, reward, terminated, _, info = env.step(0)
    assert terminated and info["collisions"] == 1 and reward == -10.0
    env.close()


def test_a_traffic_pair_is_one_entry_at_its_midpoint_and_both_cars_re_enter():
    env = make()
    env.reset(seed=0)
    scene(env, 1, 20.0, cars=[(70.0, 0, 0.0), (73.0, 0, 0.0), (120.0, 2, 15.0)])
    events = env.traffic.step(DT)
    assert events.ego_collisions == 0
    assert events.traffic_collision_x == [pytest.approx(200.0 + 71.5, abs=0.1)]
    rel = np.sort(env.traffic.snapshot().x - env.vehicle.position[0])
    assert len(rel) == 3 and np.all(rel[:2] < -100.0)  # both re-entered behind the ego
    env.close()


def test_a_traffic_collision_after_an_ego_lane_change_is_a_chain_collision():
    env = make(reward="chain_collision")
    env.reset(seed=0)
    scene(env, 1, 20.0, cars=[(40.0, 1, 15.0), (-30.0, 2, 20.0), (-27.0, 2, 12.0)])
    _, _, _, _, info = env.step(1)
    assert info["lane_changed"] and info["chain_collisions"] == 1
    assert info["reward_terms"]["chain"] == -20.0
    env.close()


# --------------------------------------------------------------------------- seeding, options
def drive(env: LaneChangeEnv, seed: int) -> list:
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace, done = [], False
    while not done:
        obs, reward, terminated, truncated, info = env.step(int(rng.integers(3)))
        snap = env.traffic.snapshot()
        trace.append((obs["grid"].tobytes(), reward, snap.x.tobytes(), snap.y.tobytes()))
        done = terminated or truncated
    return trace


def test_the_same_seed_gives_the_same_lap():
    env = make(lap_length_m=900.0)
    first = drive(env, 11)
    sumo_seed = env.traffic.seed
    second = drive(env, 11)
    assert env.traffic.seed == sumo_seed  # SUMO's --seed comes from the env's seed
    assert first == second
    other = drive(env, 12)
    assert env.traffic.seed != sumo_seed and other != first
    env.close()


def test_sumo_s_models_are_the_configured_ones():
    env = make(lap_length_m=300.0)
    assert libsumo.vehicletype.getImperfection(st.TRAFFIC_TYPE) == 0.5  # Krauss's sigma
    assert float(libsumo.simulation.getOption("lanechange.duration")) == pytest.approx(1.5 * 1.005)
    krauss = drive(env, 5)
    env.close()
    env = make(lap_length_m=300.0, sumo_car_follow_model="IDM", sumo_lane_change_model="SL2015")
    assert libsumo.vehicletype.getImperfection(st.TRAFFIC_TYPE) == -1  # IDM has no sigma
    assert float(libsumo.simulation.getOption("lateral-resolution")) == 0.8  # sublanes
    assert drive(env, 5) != krauss
    env.close()


def test_the_network_is_sumo_s_own_build_of_the_env_s_road():
    import sumolib

    env = make()
    core = env.traffic
    path = st.build_network(3, 4.0, core.x0, core.road_length, core.speed_limit / 1.005)
    net = sumolib.net.readNet(str(path))
    (edge,) = net.getEdges()
    lanes = edge.getLanes()
    assert len(lanes) == 3
    for index, lane in enumerate(lanes):
        assert lane.getWidth() == 4.0 and lane.getLength() == pytest.approx(core.road_length)
        assert lane.getSpeed() * 1.005 == pytest.approx(50 * MPH, abs=1e-5)
        (x_start, y), (x_end, _) = lane.getShape()
        assert (x_start, x_end) == (core.x0, core.x0 + core.road_length)
        assert 4.0 - y == (2 - index) * 4.0  # lcbench lane 2 - index at y = 4 - SUMO's y
    assert core.road_length >= 200.0 + 400.0 + 350.0
    env.close()


def test_sumo_keys_are_bounded_and_the_preset_composes():
    for bad in ({"sumo_car_follow_model": "Wiedemann"}, {"sumo_sigma": 2.0}):
        with pytest.raises(ConfigError) as error:
            make(**bad)
        assert next(iter(bad)) in str(error.value) and "\n" not in str(error.value)
    from pipelines._common import compose_config, to_config

    cfg = to_config(compose_config("config", ["env=sumo", "env.sumo_car_follow_model=IDM"]))
    assert cfg.env.traffic_core == "sumo" and cfg.env.sumo_car_follow_model == "IDM"
    assert cfg.env.lap_length_m == EnvConfig().lap_length_m


# --------------------------------------------------------------------------- one simulation
def _children() -> list[int]:
    """Processes whose parent is this one."""
    me, found = os.getpid(), []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as stat:
                    parent = int(stat.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
            if parent == me:
                found.append(int(entry))
    return found


def test_many_envs_opened_and_closed_leak_nothing():
    make(lap_length_m=300.0).close()  # the network and vehicle types are built once
    fds, children = len(os.listdir("/proc/self/fd")), _children()
    for k in range(40):
        env = make(lap_length_m=300.0)
        env.step(k % 3)
        env.close()
        assert not libsumo.isLoaded() and st.active_core() is None
        env.close()  # idempotent
    assert len(os.listdir("/proc/self/fd")) == fds and _children() == children


def test_an_error_inside_a_step_closes_sumo_and_the_env_recovers():
    env = make()
    libsumo.vehicle.remove(st.EGO)  # behind the core's back: its next SUMO call fails
    with pytest.raises(libsumo.TraCIException):
        env.step(0)
    assert not libsumo.isLoaded()
    with pytest.raises(st.SumoError) as error:
        env.step(0)
    assert "reset" in str(error.value) and "\n" not in str(error.value)
    env.reset(seed=1)
    assert libsumo.isLoaded() and env.step(0)[4]["distance_m"] > 0
    env.close()
    assert not libsumo.isLoaded()


def test_an_error_in_the_caller_s_code_still_closes_sumo():
    with pytest.raises(RuntimeError, match="policy failed"):
        with gym.make(ENV_ID, config=SHORT) as env:
            env.reset(seed=0)
            env.step(0)
            raise RuntimeError("policy failed")
    assert not libsumo.isLoaded()


def test_a_second_env_takes_sumo_over_and_the_first_refuses_to_step():
    first = make()
    second = make()
    assert st.active_core() is second.traffic
    with pytest.raises(st.SumoError, match="one simulation per process"):
        first.step(0)
    second.step(0)
    first.close()  # does not close the simulation it no longer has
    assert libsumo.isLoaded()
    second.close()


def test_make_laps_refuses_more_than_one_sumo_lap_per_process():
    cfg = EnvConfig.from_dict({**SHORT})
    with pytest.raises(ConfigError) as error:
        make_laps(cfg, [0, 1], "train")
    message = str(error.value)
    assert "traffic_core=sumo" in message and "seeds_per_job 1" in message
    assert "\n" not in message
    assert not libsumo.isLoaded()  # refused before any env was made
    laps = make_laps(cfg, [0], "train")
    assert type(laps) is LoopedLaps
    obs, _ = laps.reset(0, 0)
    (result,) = laps.step([0])
    assert result[4]["distance_m"] > 0
    laps.close()


def test_the_bench_measures_a_sumo_lap():
    from lcbench import bench

    result = bench.lap_throughput("sumo", max_decisions=20)
    assert result.decisions == 20 and result.sim_steps >= 20 * 15
    assert result.name.endswith("traffic_core=sumo")
    assert any("SUMO's own step" in note for note in result.notes)
    assert not libsumo.isLoaded()


def test_lane_bands_of_the_snapshot_are_the_shared_rule():
    env = make()
    env.reset(seed=2)
    for _ in range(5):
        env.step(0)
    snap = env.traffic.snapshot()
    np.testing.assert_array_equal(snap.lane, lane_of(snap.y, 4.0, 3))
    for lane in range(3):
        found = env.traffic.leader(float(env.vehicle.position[0]), lane)
        ahead = (snap.lane == lane) & (snap.x > env.vehicle.position[0])
        assert (found is None) == (not ahead.any())
        if found is not None:
            assert found[0] == pytest.approx((snap.x[ahead] - env.vehicle.position[0]).min())
    env.close()
