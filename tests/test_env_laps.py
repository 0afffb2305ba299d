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


@pytest.mark.parametrize("config", [{}, {"rules": {"enabled": True}, "traffic_density": 25.0}])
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
