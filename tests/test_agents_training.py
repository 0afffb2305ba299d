"""Training on the real environment at toy scale: seeding, repeatability, K seeds in one job,
checkpoint and resume, and the greedy policy of a checkpoint."""

from __future__ import annotations

import dataclasses
import io

import numpy as np
import pytest
import torch

from lcbench.agents.dqn import DQNLearner, train_dqn
from lcbench.agents.evaluate import run_episodes
from lcbench.agents.policies import BASELINES, greedy_policy
from lcbench.config import Config
from lcbench.env.laps import LoopedLaps, episode_seed
from lcbench.names import EPISODE_METRICS

pytestmark = pytest.mark.usefixtures("one_thread")


def _cfg(episodes: int = 3, lap: float = 150.0, seed: int = 7) -> Config:
    cfg = Config()
    cfg.env.lap_length_m, cfg.env.traffic_core = lap, "fast"
    cfg.agent.memory_size = 500
    cfg.agent.epsilon.decay = 0.99
    cfg.train.episodes, cfg.train.checkpoint_every = episodes, 1
    cfg.seed = seed
    return cfg


def _roll(laps: LoopedLaps, episode: int, steps: int = 12):
    obs, _ = laps.reset(0, episode)
    out = [obs["grid"].copy()]
    for t in range(steps):
        (step,) = laps.step([t % 3])
        out.append(step[0]["grid"].copy())
    return np.stack(out)


def test_reset_with_a_seed_fixes_the_traffic():
    """highway-env has had seeding bugs: an episode must not depend on what ran before it."""
    env_cfg = _cfg().env
    laps = LoopedLaps(env_cfg, [3], "train")
    first = _roll(laps, episode=5)
    _roll(laps, episode=6)
    again = _roll(laps, episode=5)
    fresh = _roll(LoopedLaps(env_cfg, [3], "train"), episode=5)
    other = _roll(laps, episode=7)
    assert np.array_equal(first, again) and np.array_equal(first, fresh)
    assert not np.array_equal(first, other)


def test_episode_seeds_are_distinct_and_disjoint_between_stages():
    train = {episode_seed(s, "train", e) for s in range(5) for e in range(200)}
    test = {episode_seed(s, "test", e) for s in range(5) for e in range(200)}
    assert len(train) == 1000 and len(test) == 1000
    assert not train & test


def _train(cfgs, resumes=None):
    checkpoints: dict[int, list[dict]] = {}

    def keep(agent, state, records):
        buffer = io.BytesIO()
        torch.save(state, buffer)  # the real round trip: weights_only load
        buffer.seek(0)
        checkpoints.setdefault(agent, []).append(torch.load(buffer, weights_only=True))

    learner, records, timings = train_dqn(cfgs, keep, resumes, progress=False)
    return learner, records, checkpoints, timings


def test_same_config_and_seed_give_identical_episodes_and_resume_matches():
    cfg = _cfg(episodes=3)
    learner, (records,), checkpoints, (timing,) = _train([cfg])
    assert [r["episode"] for r in records] == [0, 1, 2]
    assert learner.updates[0] > 0
    assert timing["decisions"] == sum(r["decisions"] for r in records)
    assert set(timing) >= {"decisions_per_s", "update_ms", "share_simulation", "share_update"}
    assert all(set(EPISODE_METRICS["train"]) <= set(r) for r in records)
    _, (again,), _, _ = _train([cfg])
    assert again == records
    # resume from the checkpoint after episode 1: episode 2 comes out exactly the same
    _, (resumed,), later, (resumed_timing,) = _train([cfg], resumes=[checkpoints[0][0]])
    assert resumed == records
    # each checkpoint holds its segment's cost so far, for a resume to log if this call dies
    for n, checkpoint in enumerate(checkpoints[0], start=1):
        segment = checkpoint["segment"]
        assert segment["first_episode"] == 0
        assert segment["perf"]["decisions"] == sum(r["decisions"] for r in records[:n])
        assert 0 < segment["perf"]["seconds"] <= timing["seconds"]
    assert checkpoints[0][-1]["segment"]["perf"]["updates"] == timing["updates"]
    last = later[0][-1]
    assert last["segment"]["first_episode"] == 1
    assert last["segment"]["perf"]["decisions"] == records[1]["decisions"] + records[2]["decisions"]
    assert resumed_timing["decisions"] == last["segment"]["perf"]["decisions"]


def test_a_seed_trained_beside_others_gives_what_it_gives_alone():
    """K = 1 vs K = 3 on a short run: per-episode records and final weights bitwise equal, also
    when the seed resumes from a checkpoint while its neighbours start fresh."""
    alone, (records,), checkpoints, _ = _train([_cfg(seed=5)])
    cfgs = [_cfg(seed=s) for s in (4, 5, 6)]
    shared, together, _, timings = _train(cfgs)
    assert together[1] == records
    assert torch.equal(shared.online.flat[1], alone.online.flat[0])
    assert torch.equal(shared.target.flat[1], alone.target.flat[0])
    assert together[0] != records and together[2] != records  # they did their own laps
    assert [t["agents"] for t in timings] == [3, 3, 3]
    resumed, again, _, _ = _train(cfgs, resumes=[None, checkpoints[0][0], None])
    assert again[1] == records and again[0] == together[0]
    assert torch.equal(resumed.online.flat[1], alone.online.flat[0])


def _pooled(cfg: Config, method: str, reward: str) -> Config:
    cfg.method.name, cfg.env.reward = method, reward
    cfg.env.rules.enabled = method == "rule_dqn"
    return cfg


def test_agents_of_other_methods_and_rewards_in_one_job_give_what_they_give_alone():
    """DQN with the paper's reward and rule-based DQN with another reward, one learner and one
    traffic core: each agent's records and weights are bitwise those it gets alone."""
    dqn = _pooled(_cfg(seed=5), "dqn", "paper")
    rule_dqn = _pooled(_cfg(seed=5), "rule_dqn", "no_lane_change_cost")
    pooled, together, _, timings = _train([dqn, rule_dqn])
    for agent, cfg in enumerate((dqn, rule_dqn)):
        alone, (records,), _, _ = _train([cfg])
        assert together[agent] == records
        assert torch.equal(pooled.online.flat[agent], alone.online.flat[0])
        assert torch.equal(pooled.target.flat[agent], alone.target.flat[0])
    assert together[0] != together[1]  # the same seed and traffic, other rewards and rules
    assert [t["agents"] for t in timings] == [2, 2]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda c: setattr(c.agent, "lr", 0.01), "share agent"),
        (lambda c: setattr(c.env, "traffic_density", 20.0), "share env.traffic_density"),
        (lambda c: setattr(c.method, "name", "keep_lane"), "share a method unless all learn"),
    ],
)
def test_a_job_refuses_agents_that_do_not_share_its_learner_road_or_traffic(change, message):
    from lcbench.config import pool_mismatch
    from lcbench.errors import ConfigError

    other = _cfg(seed=6)
    change(other)
    assert message in pool_mismatch([_cfg(seed=5), other])
    with pytest.raises(ConfigError, match=message):
        train_dqn([_cfg(seed=5), other], lambda *_: None, progress=False)
    assert pool_mismatch([_cfg(seed=5), _pooled(_cfg(seed=6), "rule_dqn", "speed_only")]) is None


@pytest.mark.parametrize("slot", [0, 1, 2])
def test_the_code_learners_seed_gives_what_it_gives_alone_in_every_slot(slot):
    """The published code's update shape (16 steps of one transition per decision): its
    one-row matrix products are where MKL's rounding followed the weights' memory alignment on
    an AMD EPYC (agent 1 of 3 once ended with other weights than alone), which the flat
    layout's padding (network.ALIGN) removes."""

    def code(seed: int) -> Config:
        cfg = _cfg(seed=seed)
        cfg.agent.updates_per_decision, cfg.agent.update_batch = 16, 1
        return cfg

    alone, (records,), _, _ = _train([code(5)])
    seeds = [4, 6]
    seeds.insert(slot, 5)
    shared, together, _, _ = _train([code(s) for s in seeds])
    assert together[slot] == records
    assert torch.equal(shared.online.flat[slot], alone.online.flat[0])
    assert torch.equal(shared.adam.exp_avg_sq[slot], alone.adam.exp_avg_sq[0])


def test_reloaded_checkpoint_picks_the_same_greedy_actions():
    learner, _, checkpoints, _ = _train([_cfg(episodes=2)])
    final = checkpoints[0][-1]
    obs = [
        {
            "grid": np.random.default_rng(i).uniform(-0.5, 1, (45, 3)).astype(np.float32),
            "ego": np.array([0.9, 1.0, float(i % 2)], dtype=np.float32),
        }
        for i in range(32)
    ]
    grid = torch.stack([torch.as_tensor(o["grid"]) for o in obs])
    ego = torch.stack([torch.as_tensor(o["ego"]) for o in obs])
    with torch.no_grad():
        q = learner.online(grid.unsqueeze(0), ego.unsqueeze(0))[0]
    expected = q.argmax(-1).tolist()
    policy = greedy_policy(final["q_network"])
    assert [policy(o) for o in obs] == expected
    reloaded = DQNLearner(_cfg().agent, [7])
    reloaded.load_state_dict(0, final["agent"])
    assert torch.equal(reloaded.online.flat, learner.online.flat)
    assert reloaded.updates == learner.updates and len(reloaded.memory) == len(learner.memory)


@pytest.mark.parametrize(
    "name, density, vetoes",
    [
        ("keep_lane", 10.0, "none"),
        ("mobil", 10.0, "none"),  # the filter off
        ("rules_only", 10.0, "none"),  # it asks only for lanes the filter allows
        ("mobil", 30.0, "some"),  # the filter on, in denser traffic: it cancels requests
    ],
)
def test_baselines_drive_a_lap(name, density, vetoes):
    cfg = _cfg(lap=400.0)
    cfg.env.rules.enabled = name == "rules_only" or vetoes == "some"
    cfg.env.traffic_density = density
    laps = LoopedLaps(cfg.env, [0], "test")
    policy = BASELINES[name](laps.envs[0])
    obs, info = laps.reset(0, 0)
    actions, done = [], False
    while not done:
        actions.append(policy(obs))
        ((obs, _, terminated, truncated, info),) = laps.step([actions[-1]])
        done = terminated or truncated
    assert info["distance_m"] >= 400.0
    if name == "keep_lane":
        assert set(actions) == {0} and info["episode_lane_changes"] == 0
    else:  # they only ask for lanes that exist: every request is executed or vetoed
        requests = sum(a != 0 for a in actions)
        assert requests > 0
        assert info["episode_lane_changes"] == requests - info["episode_rule_vetoes"]
        assert (info["episode_rule_vetoes"] > 0) == (vetoes == "some")
        assert info["episode_lane_changes"] > 0


def test_test_episodes_carry_every_metric_the_report_reads():
    records = run_episodes(_cfg().env, BASELINES["keep_lane"], 0, 2, progress=False)
    assert [r["episode"] for r in records] == [0, 1]
    assert all(set(EPISODE_METRICS["test"]) <= set(r) for r in records)


def test_one_uniform_buffer_trains_too():
    cfg = _cfg(episodes=2)
    cfg.agent.two_memories = False
    learner, (records,), _, _ = _train([cfg])
    assert learner.memory.names == ("all",)
    assert len(learner.memory) == sum(r["decisions"] for r in records)
    assert learner.updates[0] == sum(r["decisions"] for r in records) - 15  # from the 16th


def test_configs_of_a_job_differ_in_their_seed_only():
    from lcbench.config import per_seed

    cfg = dataclasses.replace(_cfg(), seeds=[3, 1, 8])
    runs = per_seed(cfg)
    assert [c.seed for c in runs] == [3, 1, 8] and all(c.seeds == [] for c in runs)
    assert per_seed(_cfg(seed=4))[0].seed == 4
