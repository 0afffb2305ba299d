"""The environment on real highway-env: spaces, encoding, reward cases, filter, laps, bad config."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lcbench  # noqa: F401  (registers the environment)
from lcbench.env import ENV_ID, ConfigError, LaneChangeEnv
from lcbench.env.ego import MPH
from lcbench.env.observation import encode
from lcbench.env.traffic import lane_band, lane_of

SHORT = {"lap_length_m": 400.0}


def make(**config) -> LaneChangeEnv:
    return LaneChangeEnv(config={**SHORT, **config})


def scene(env: LaneChangeEnv, ego_lane: int, ego_speed: float, cars) -> None:
    """Put the ego at (x=200, lane, speed) and the cars at (dx, lane, speed m/s)."""
    ego = env.vehicle
    ego.position = np.array([200.0, ego_lane * env.config["lane_width"]])
    ego.heading = 0.0
    ego.speed = ego_speed
    ego.target_lane_index = ("0", "1", ego_lane)
    ego.on_state_update()
    env.traffic.place([(200.0 + dx, lane, speed, speed) for dx, lane, speed in cars])
    env.observation_type.observe()


# --------------------------------------------------------------------------- spaces and wrappers
def test_gymnasium_check_env_passes():
    env = gym.make(ENV_ID, config=SHORT)
    check_env(env.unwrapped, skip_render_check=True)


def test_torchrl_gym_wrapper_passes_check_env_specs():
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv(ENV_ID, config=SHORT)
    check_env_specs(env, seed=0)


# --------------------------------------------------------------------------- observation encoding
def test_cars_land_on_the_rows_the_paper_gives():
    grid = encode(
        ego_x=100.0,
        ego_lane=1,
        ego_speed_mph=40.0,
        cars_x=np.array([110.0, 159.0, 162.5, 70.0, 64.0, 97.0]),
        cars_lane=np.array([0, 1, 2, 2, 0, 1]),
        cars_speed_mph=np.array([30.0, 20.0, 45.0, 35.0, 10.0, 25.0]),
    )["grid"]
    expected = np.ones((45, 3), dtype=np.float32)
    expected[28:32, 1] = 0.40  # the ego's own rows, positive
    expected[22:26, 0] = -0.30  # ds = 10 -> q = 27 - 5 = 22
    expected[0:2, 1] = -0.20  # ds = 59 -> q = -2: partly out of range, rows 0..1
    # ds = 62.5 -> q = -4: rows -4..-1, just outside: not drawn
    expected[42:45, 2] = -0.35  # ds = -30 -> q = 42: rows 42..44 (45 clipped)
    # ds = -36 -> q = 45: outside behind, not drawn
    expected[29:33, 1] = -0.25  # ds = -3 -> q = 29: overlaps and overwrites the ego
    np.testing.assert_allclose(grid, expected, atol=1e-6)


@pytest.mark.parametrize("lane, left, right", [(0, 0.0, 1.0), (1, 1.0, 1.0), (2, 1.0, 0.0)])
def test_ego_vector_in_each_lane(lane, left, right):
    ego = encode(0.0, lane, 45.0, np.array([]), np.array([], int), np.array([]))["ego"]
    np.testing.assert_allclose(ego, [0.9, left, right], atol=1e-6)


def test_environment_observation_matches_encoding_of_its_scene():
    env = make(traffic_core="highway_env")
    env.reset(seed=1)
    scene(env, ego_lane=2, ego_speed=20.0, cars=[(20.0, 2, 15.0), (-10.0, 0, 10.0)])
    obs = env.observation
    assert obs["grid"][28:32, 2] == pytest.approx(20.0 / MPH / 100)
    assert obs["grid"][17:21, 2] == pytest.approx(-15.0 / MPH / 100)
    assert obs["grid"][32:36, 0] == pytest.approx(-10.0 / MPH / 100)
    np.testing.assert_allclose(obs["ego"], [20.0 / MPH / 50, 1.0, 0.0], atol=1e-6)
    assert env.observation_space.contains(obs)


# --------------------------------------------------------------------------- reward cases
def test_normal_drive_gets_speed_reward():
    env = make()
    env.reset(seed=0)
    scene(env, 1, 20.0, cars=[])
    _, reward, *_, info = env.step(0)
    v = info["speed_mph"]
    assert reward == pytest.approx(0.04 * (v - 25.0))
    assert info["reward_terms"]["speed"] == pytest.approx(reward)
    assert not info["lane_changed"] and not info["lane_change_requested"]


def test_illegal_lane_change_keeps_lane_and_costs_r_ch1():
    env = make()
    env.reset(seed=0)
    scene(env, 0, 20.0, cars=[(30.0, 0, 15.0)])
    _, reward, *_, info = env.step(2)  # left from the leftmost lane
    assert reward == -5.0
    assert info["illegal_lane_change"] and not info["lane_changed"] and info["lane"] == 0


def test_invalid_lane_change_with_empty_road_ahead_costs_r_ch2():
    env = make()
    env.reset(seed=0)
    scene(env, 1, 20.0, cars=[])
    _, reward, *_, info = env.step(2)
    assert reward == -3.0
    assert info["invalid_lane_change"] and info["lane_changed"] and info["lane"] == 0


def test_legal_lane_change_gets_speed_reward_plus_r_ch3():
    env = make()
    env.reset(seed=0)
    scene(env, 1, 20.0, cars=[(40.0, 1, 15.0)])
    _, reward, *_, info = env.step(1)
    assert info["lane_changed"] and not info["invalid_lane_change"] and info["lane"] == 2
    assert info["reward_terms"]["lane_change"] == -1.0
    assert reward == pytest.approx(0.04 * (info["speed_mph"] - 25.0) - 1.0)


def test_collision_costs_r_co_and_the_lap_goes_on():
    env = make(ego_follow_distance_m=0.0)
    env.reset(seed=0)
    scene(env, 1, 22.0, cars=[(12.0, 1, 0.5)])
    _, reward, terminated, truncated, info = env.step(0)
    assert info["collisions"] >= 1 and info["episode_collisions"] >= 1
    assert reward == -10.0
    assert not terminated and not truncated
    _, _, terminated, _, info = env.step(0)
    assert not terminated and info["collisions"] == 0  # the other car was removed


def test_collision_terminates_when_asked():
    env = make(ego_follow_distance_m=0.0, collision_terminates=True)
    env.reset(seed=0)
    scene(env, 1, 22.0, cars=[(12.0, 1, 0.5)])
    _, _, terminated, _, _ = env.step(0)
    assert terminated


@pytest.mark.parametrize(
    "variant, expected",
    [("original_code", -20.0), ("heavy_collision", -50.0), ("speed_only", -10.0)],
)
def test_reward_variants_change_the_collision_term(variant, expected):
    env = make(reward=variant, ego_follow_distance_m=0.0)
    env.reset(seed=0)
    scene(env, 1, 22.0, cars=[(12.0, 1, 0.5)])
    _, reward, *_ = env.step(0)
    assert reward == expected


def test_speed_only_does_not_punish_illegal_changes():
    env = make(reward="speed_only")
    env.reset(seed=0)
    scene(env, 0, 20.0, cars=[(30.0, 0, 15.0)])
    _, reward, *_, info = env.step(2)
    assert info["illegal_lane_change"]
    assert reward == pytest.approx(0.04 * (info["speed_mph"] - 25.0))


def test_chain_collision_after_an_ego_lane_change_is_counted_and_penalised():
    env = make(reward="chain_collision")
    env.reset(seed=0)
    # Two cars already overlapping behind the ego in the lane it moves into.
    scene(env, 1, 20.0, cars=[(40.0, 1, 15.0), (-30.0, 2, 20.0), (-27.0, 2, 12.0)])
    _, reward, *_, info = env.step(1)
    assert info["lane_changed"] and info["chain_collisions"] == 1
    assert info["reward_terms"]["chain"] == -20.0
    assert info["episode_chain_collisions"] == 1


def test_traffic_collision_without_an_ego_lane_change_is_not_a_chain_collision():
    env = make(reward="chain_collision")
    env.reset(seed=0)
    scene(env, 1, 20.0, cars=[(-30.0, 2, 20.0), (-27.0, 2, 12.0)])
    _, _, *_, info = env.step(0)
    assert info["chain_collisions"] == 0


# --------------------------------------------------------------------------- rule filter
def test_rule_filter_cancels_a_change_into_a_car_alongside():
    env = make(rules={"enabled": True})
    env.reset(seed=0)
    scene(env, 1, 20.0, cars=[(40.0, 1, 15.0), (2.0, 0, 20.0)])
    _, reward, *_, info = env.step(2)
    assert info["rule_vetoed"] and not info["lane_changed"] and info["lane"] == 1
    assert info["reward_terms"]["lane_change"] == 0.0
    assert info["episode_rule_vetoes"] == 1


def test_rule_filter_cancels_a_change_into_a_car_closing_fast_from_behind():
    env = make(rules={"enabled": True})
    env.reset(seed=0)
    scene(env, 1, 12.0, cars=[(40.0, 1, 10.0), (-25.0, 2, 30.0)])
    _, _, *_, info = env.step(1)
    assert info["rule_vetoed"] and info["lane"] == 1


def test_rule_filter_lets_a_change_into_an_empty_lane_through():
    env = make(rules={"enabled": True})
    env.reset(seed=0)
    scene(env, 1, 20.0, cars=[(40.0, 1, 15.0)])
    _, _, *_, info = env.step(1)
    assert not info["rule_vetoed"] and info["lane_changed"] and info["lane"] == 2


def test_original_code_charges_a_vetoed_request():
    env = make(rules={"enabled": True}, reward="original_code")
    env.reset(seed=0)
    scene(env, 1, 20.0, cars=[(40.0, 1, 15.0), (2.0, 0, 20.0)])
    _, _, *_, info = env.step(2)
    assert info["rule_vetoed"] and info["reward_terms"]["lane_change"] == -1.0


# --------------------------------------------------------------------------- laps
def run_lap(env: LaneChangeEnv, seed: int, policy=None):
    """Drive a lap, returning per-sim-step ego speeds and per-decision ego positions."""
    rng = np.random.default_rng(seed)
    speeds: list[float] = []
    env.frame_callback = lambda: speeds.append(float(env.vehicle.speed))
    env.reset(seed=seed)
    positions, done, info = [], False, {}
    while not done:
        action = policy(rng) if policy else int(rng.integers(3))
        _, _, terminated, truncated, info = env.step(action)
        positions.append(tuple(env.vehicle.position))
        done = terminated or truncated
    return speeds, positions, info


def test_ego_never_exceeds_the_speed_limit_and_traffic_stays_around_it():
    env = LaneChangeEnv(config={"lap_length_m": 2000.0})
    speeds, _, info = run_lap(env, seed=3)
    assert max(speeds) <= 50.0 * MPH + 1e-9
    assert info["distance_m"] >= 2000.0
    snap = env.traffic.snapshot()
    ego_x = env.vehicle.position[0]
    near = np.abs(snap.x - ego_x) < 150.0
    assert len(snap.x) >= env.traffic.params.vehicles_count - 2
    assert near.sum() >= 5


def test_same_seed_gives_the_same_trajectory_twice():
    env = LaneChangeEnv(config={"lap_length_m": 600.0})
    _, first, _ = run_lap(env, seed=11)
    _, second, _ = run_lap(env, seed=11)
    _, other, _ = run_lap(env, seed=12)
    assert first == second
    assert first != other


def test_rgb_array_rendering_works_headless(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = LaneChangeEnv(config=SHORT, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0
    env.close()


def test_episode_video_helper_writes_a_file(tmp_path, monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    from lcbench.env.video import record_episode

    path = record_episode(
        lambda env: lambda obs: 0,
        tmp_path / "lap.gif",
        config=SHORT,
        seed=0,
        max_seconds=3.0,
        fps=5,
    )
    assert path.exists() and path.stat().st_size > 1000


def test_gif_frames_are_the_pictures_imageio_writes(tmp_path, monkeypatch):
    """The shared-palette GIF decodes to the rendered frames exactly, as imageio's per-frame
    adaptive palettes do; frames with more colours than a palette go to imageio."""
    import imageio.v2 as imageio

    from lcbench.env.video import palette_frames, save_gif

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = LaneChangeEnv(config=SHORT, render_mode="rgb_array")
    env.reset(seed=0)
    frames = []
    for action in (0, 1, 0, 2, 0):
        env.step(action)
        frames.append(env.render())
    env.close()
    frames.append(np.zeros_like(frames[0]))  # a colour the first frames may not have
    save_gif(frames, tmp_path / "ours.gif", fps=5)
    imageio.mimsave(tmp_path / "imageio.gif", frames, duration=200, loop=0)
    ours = imageio.mimread(tmp_path / "ours.gif")
    theirs = imageio.mimread(tmp_path / "imageio.gif")
    assert len(ours) == len(theirs) == len(frames)
    for mine, other, frame in zip(ours, theirs, frames, strict=True):
        assert np.array_equal(mine[..., :3], frame) and np.array_equal(other[..., :3], frame)

    rng = np.random.default_rng(0)
    noisy = [rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)]  # 256 colours and more
    assert palette_frames(noisy) is None
    save_gif(noisy, tmp_path / "noisy.gif", fps=5)
    assert imageio.mimread(tmp_path / "noisy.gif")[0].shape[:2] == (16, 16)


# --------------------------------------------------------------------------- bad config
@pytest.mark.parametrize(
    "config, key",
    [
        ({"reward": "nope"}, "reward"),
        ({"traffic_density": -1.0}, "traffic_density"),
        ({"lap_length_m": 0}, "lap_length_m"),
        ({"lanes_count": 4}, "lanes_count"),
        ({"traffic_core": "warp"}, "traffic_core"),
        ({"rules": {"enabled": True, "horizon": 5}}, "rules.horizon"),
        ({"reward_overrides": {"r_xx": 1.0}}, "r_xx"),
        ({"lap_lenght_m": 100}, "lap_lenght_m"),
    ],
)
def test_bad_config_fails_at_construction_with_one_line(config, key):
    with pytest.raises(ConfigError) as error:
        gym.make(ENV_ID, config=config)
    message = str(error.value)
    assert key in message and "\n" not in message


def test_trajectory_history_rendering_works(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = LaneChangeEnv(config={**SHORT, "show_trajectories": True}, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(0)
    assert env.render().std() > 0
    env.close()


def test_lane_band_scalar_and_vector_agree():
    """The ego (scalar, per step) and the traffic snapshots (arrays) use one lane-band rule."""
    y = np.linspace(-6.0, 14.0, 401)
    bands = lane_of(y, 4.0, 3)
    assert bands.tolist() == [lane_band(float(v), 4.0, 3) for v in y]
    assert bands[0] == 0 and bands[-1] == 2
    assert lane_band(1.99, 4.0, 3) == 0 and lane_band(2.0, 4.0, 3) == 1
