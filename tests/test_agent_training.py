"""Training on the real environment at toy scale: seeding, repeatability, checkpoint and resume."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from lcbench.agents.dqn import DQNAgent, train_dqn
from lcbench.agents.envs import make_gym_env
from lcbench.agents.evaluate import run_episodes
from lcbench.agents.policies import BASELINES, greedy_policy
from lcbench.config import Config
from lcbench.names import EPISODE_METRICS


def _cfg(episodes: int = 3, lap: float = 150.0) -> Config:
    cfg = Config()
    cfg.env.lap_length_m, cfg.env.traffic_core = lap, "fast"
    cfg.agent.memory_size = 500
    cfg.agent.epsilon.decay = 0.99
    cfg.train.episodes, cfg.train.checkpoint_every = episodes, 1
    cfg.seed = 7
    return cfg


def _roll(env, episode: int, steps: int = 12):
    env.next_episode = episode
    obs, _ = env.reset()
    out = [obs["grid"].copy()]
    for t in range(steps):
        obs, *_ = env.step(t % 3)
        out.append(obs["grid"].copy())
    return np.stack(out)


def test_reset_with_a_seed_fixes_the_traffic():
    """highway-env has had seeding bugs: an episode must not depend on what ran before it."""
    env_cfg = _cfg().env
    env = make_gym_env(env_cfg, run_seed=3, stage="train")
    first = _roll(env, episode=5)
    _roll(env, episode=6)
    again = _roll(env, episode=5)
    fresh = _roll(make_gym_env(env_cfg, run_seed=3, stage="train"), episode=5)
    other = _roll(env, episode=7)
    assert np.array_equal(first, again) and np.array_equal(first, fresh)
    assert not np.array_equal(first, other)


def _train(cfg, resume=None):
    checkpoints = []

    def keep(state, records):
        buffer = io.BytesIO()
        torch.save(state, buffer)  # the real round trip: weights_only load
        buffer.seek(0)
        checkpoints.append(torch.load(buffer, weights_only=True))

    agent, records, timing = train_dqn(cfg, keep, resume=resume, progress=False)
    return agent, records, checkpoints, timing


def test_same_config_and_seed_give_identical_episodes_and_resume_matches():
    cfg = _cfg(episodes=3)
    agent, records, checkpoints, timing = _train(cfg)
    assert [r["episode"] for r in records] == [0, 1, 2]
    assert agent.updates > 0 and timing["decisions"] == sum(r["decisions"] for r in records)
    assert set(timing) >= {"decisions_per_s", "update_ms", "share_simulation", "share_update"}
    assert all(set(EPISODE_METRICS["train"]) <= set(r) for r in records)
    _, again, _, _ = _train(cfg)
    assert again == records
    # resume from the checkpoint after episode 1: episode 2 comes out exactly the same
    _, resumed, _, _ = _train(cfg, resume=checkpoints[0])
    assert resumed == records


def test_reloaded_checkpoint_picks_the_same_greedy_actions():
    cfg = _cfg(episodes=2)
    agent, _, checkpoints, _ = _train(cfg)
    final = checkpoints[-1]
    obs = [
        {
            "grid": np.random.default_rng(i).uniform(-0.5, 1, (45, 3)).astype(np.float32),
            "ego": np.array([0.9, 1.0, float(i % 2)], dtype=np.float32),
        }
        for i in range(32)
    ]
    td = TensorDict(
        grid=torch.stack([torch.as_tensor(o["grid"]) for o in obs]),
        ego=torch.stack([torch.as_tensor(o["ego"]) for o in obs]),
        batch_size=[32],
    )
    with torch.no_grad():
        expected = agent.actor(td)["action"].tolist()
    policy = greedy_policy(final["q_network"])
    assert [policy(o) for o in obs] == expected
    reloaded = DQNAgent(cfg.agent)
    reloaded.load_state_dict(final["agent"])
    with torch.no_grad():
        assert reloaded.actor(td.clone())["action"].tolist() == expected
    assert reloaded.updates == agent.updates and len(reloaded.memory) == len(agent.memory)


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baselines_drive_a_lap(name):
    cfg = _cfg()
    cfg.env.rules.enabled = name == "rules_only"
    env = make_gym_env(cfg.env, run_seed=0, stage="test")
    policy = BASELINES[name](env)
    obs, info = env.reset()
    actions, done = [], False
    while not done:
        actions.append(policy(obs))
        obs, _, terminated, truncated, info = env.step(actions[-1])
        done = terminated or truncated
    assert set(actions) <= {0, 1, 2}
    if name == "keep_lane":
        assert info["episode_lane_changes"] == 0


def test_test_episodes_carry_every_metric_the_report_reads():
    records = run_episodes(_cfg().env, BASELINES["keep_lane"], 0, 2, progress=False)
    assert [r["episode"] for r in records] == [0, 1]
    assert all(set(EPISODE_METRICS["test"]) <= set(r) for r in records)


def test_one_uniform_buffer_trains_too():
    cfg = _cfg(episodes=2)
    cfg.agent.two_memories = False
    agent, records, _, _ = _train(cfg)
    assert list(agent.memory.buffers) == ["all"]
    assert len(agent.memory) == sum(r["decisions"] for r in records)
    assert agent.updates == sum(r["decisions"] for r in records) - 15  # from the 16th decision
