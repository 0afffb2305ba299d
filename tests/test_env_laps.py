"""K laps driven together: each lap is the lap it would be alone, bitwise, on the fast core's
joint arrays as on K separate envs; a lap that sits out waits without moving."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lcbench.env import EnvConfig
from lcbench.env.laps import FastLapsEnv, LoopedLaps, make_laps

SEEDS = [3, 5, 8]


def drive(laps, episodes=2, sit_out=None):
    """Seeded random decisions per lap; lap `sit_out` skips every third decision point."""
    rng = [np.random.default_rng(100 + k) for k in range(len(SEEDS))]
    trace = {k: [] for k in range(len(SEEDS))}
    for episode in range(episodes):
        for k in range(len(SEEDS)):
            obs, _ = laps.reset(k, episode)
            trace[k].append(obs["grid"].tobytes())
        done = [False] * len(SEEDS)
        turn = 0
        while not all(done):
            turn += 1
            actions = [
                None if done[k] or (k == sit_out and turn % 3 == 0) else int(rng[k].integers(3))
                for k in range(len(SEEDS))
            ]
            for k, result in enumerate(laps.step(actions)):
                if result is None:
                    continue
                obs, reward, terminated, truncated, info = result
                trace[k].append((obs["grid"].tobytes(), reward, json.dumps(info, sort_keys=True)))
                done[k] = terminated or truncated
    return trace


CODE_WORLD = {  # every option of the published code's world the fast core has
    "ego_speed_rule": "original_code",
    "traffic_sees_ego": False,
    "struck_cars_stay": True,
    "collision_shape": "box",
    "rules": {"enabled": True, "check": "both"},
    "traffic_density": 25.0,
}


@pytest.mark.parametrize(
    "config",
    [{}, {"rules": {"enabled": True}, "traffic_density": 25.0}, CODE_WORLD],
    ids=["default", "rules", "code_world"],
)
def test_joint_laps_are_each_the_lap_alone(config):
    cfg = EnvConfig.from_dict({"lap_length_m": 900.0, **config})
    alone = drive(LoopedLaps(cfg, SEEDS, "train"))
    joint = drive(FastLapsEnv(cfg, SEEDS, "train"))
    for k in range(len(SEEDS)):
        assert joint[k] == alone[k], k
    assert alone[0] != alone[1]


def test_a_lap_that_sits_out_waits_without_moving():
    cfg = EnvConfig.from_dict({"lap_length_m": 600.0})
    alone = drive(LoopedLaps(cfg, SEEDS, "test"), episodes=1)
    waiting = drive(FastLapsEnv(cfg, SEEDS, "test"), episodes=1, sit_out=1)
    # lap 1 decided at other turns (its neighbours stepped meanwhile), the same decisions
    assert waiting == alone


def test_the_fast_core_gets_joint_laps_and_the_others_looped_envs():
    assert isinstance(make_laps(EnvConfig(), SEEDS, "train"), FastLapsEnv)
    stock = make_laps(EnvConfig(traffic_core="highway_env"), SEEDS, "train")
    assert type(stock) is LoopedLaps


def test_laps_crashing_in_the_same_step_are_each_resolved_as_alone():
    """Every lap has an overlapping pair ahead of its ego: all crash in the first step, and
    resolving lap 0 (its cars leave and re-enter as new rows) must not disturb laps 1 and 2."""
    cfg = EnvConfig.from_dict({"lap_length_m": 900.0})
    results = []
    for laps in (LoopedLaps(cfg, SEEDS, "train"), FastLapsEnv(cfg, SEEDS, "train")):
        for k, env in enumerate(laps.envs):
            laps.reset(k, 0)
            x = float(env.vehicle.position[0])
            pair = [(x + 40.0 + 3.0 * i, 0, 15.0, 15.0) for i in range(2)]
            env.traffic.place(pair + [(x + 20.0 * k - 30.0, 2, 20.0, 20.0)])
        steps = laps.step([0, 0, 0])
        snaps = [env.traffic.snapshot() for env in laps.envs]
        results.append(
            [
                (s[-1], snap.x.tobytes(), snap.lane.tobytes())
                for s, snap in zip(steps, snaps, strict=True)
            ]
        )
    assert results[1] == results[0]
