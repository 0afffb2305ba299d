"""Golden digests of what a run computes, stored next to the semantics versions they belong to.

A change that alters a trajectory or an update without bumping `lcbench.semantics` fails here
(so no stale run can be reused under a hash that did not change); a bump must update
tests/golden/semantics.json in the same commit, so review sees both. The learner's digest is
kept per kind of CPU (`lcbench.semantics.cpu_kind`): its float rounding differs between an
Intel Xeon and an AMD EPYC; the environment's and the short training run's digests are the same
on both. The fused kernels' learner digest (`agent.kernels=fused`) is kept per CPU kind too. On
a CPU kind with no recorded learner digest that check is skipped, saying so. To
regenerate after a deliberate change and a bump (other CPU kinds' learner digests are then
dropped: record them on such a machine), or to record this CPU kind's (unchanged learner):

    .venv/bin/python tests/test_semantics.py --write
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

GOLDEN = Path(__file__).with_name("golden") / "semantics.json"
LAPS = (
    {"lap_length_m": 1200.0},
    {"lap_length_m": 700.0, "rules": {"enabled": True}, "reward": "original_code"},
    {"lap_length_m": 500.0, "traffic_core": "highway_env", "traffic_density": 20.0},
)


def _feed(h, *arrays) -> None:
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())


def env_digest() -> str:
    """Observations, rewards and every info value of seeded laps with a seeded random policy."""
    from lcbench.env import LaneChangeEnv

    h = hashlib.sha256()
    for config in LAPS:
        env = LaneChangeEnv(config=config)
        for seed in (0, 1):
            obs, info = env.reset(seed=seed)
            rng = np.random.default_rng(seed)
            done = False
            while not done:
                _feed(h, obs["grid"], obs["ego"])
                h.update(json.dumps(info, sort_keys=True).encode())
                obs, reward, terminated, truncated, info = env.step(int(rng.integers(3)))
                _feed(h, np.float64(reward))
                done = terminated or truncated
    return h.hexdigest()[:16]


def learner_digest(kernels: str = "reference") -> str:
    """Losses, epsilon and final weights of two agents (one job) fed a fixed transition stream,
    with the reference kernels or `agent.kernels=fused`."""
    from lcbench.agents.dqn import DQNLearner
    from lcbench.agents.replay import Transitions
    from lcbench.config import AgentConfig

    torch.set_num_threads(1)
    learner = DQNLearner(AgentConfig(memory_size=300, kernels=kernels), seeds=[0, 1])
    g = torch.Generator().manual_seed(1)
    h = hashlib.sha256()
    for i in range(400):
        transition = Transitions(
            grid=torch.rand(2, 45, 3, generator=g) * 2 - 1,
            ego=torch.rand(2, 3, generator=g),
            action=torch.randint(0, 3, (2,), generator=g),
            reward=torch.randn(2, generator=g),
            next_grid=torch.rand(2, 45, 3, generator=g) * 2 - 1,
            next_ego=torch.rand(2, 3, generator=g),
            terminated=torch.tensor([i % 97 == 96, i % 89 == 88]),
        )
        learner.store(transition, [0, 1])
        episodes = [i // 40, i // 40]
        for agent, loss in sorted(learner.update([0, 1] if i % 5 else [1], episodes).items()):
            _feed(h, np.float64(loss), np.int64(agent))
        _feed(h, np.float64(learner.epsilon(0)))
        _feed(h, np.array(learner.act(transition.grid, transition.ego, [0.3, 0.3])))
    for agent in (0, 1):
        for key, value in sorted(learner.q_network(agent).items()):
            h.update(key.encode())
            _feed(h, value.numpy())
    return h.hexdigest()[:16]


def training_digest() -> str:
    """Episode records and the final Q-network of a short real training run (env and learner)."""
    from lcbench.agents.dqn import train_dqn
    from lcbench.config import Config

    torch.set_num_threads(1)
    cfg = Config()
    cfg.env.lap_length_m = 150.0
    cfg.agent.memory_size = 500
    cfg.agent.epsilon.decay = 0.99
    cfg.train.episodes, cfg.train.checkpoint_every = 2, 1
    cfg.seed = 7
    checkpoints = []
    _, (records,), _ = train_dqn(
        [cfg], lambda agent, state, _: checkpoints.append(state), progress=False
    )
    h = hashlib.sha256(json.dumps(records, sort_keys=True).encode())
    for key, value in sorted(checkpoints[-1]["q_network"].items()):
        h.update(key.encode())
        _feed(h, value.numpy())
    return h.hexdigest()[:16]


def current() -> dict:
    from lcbench import semantics

    return {
        "versions": {"env": semantics.ENV, "learner": semantics.LEARNER},
        "digests": {"env": env_digest(), "training": training_digest()},
        "learner_digests": {semantics.cpu_kind(): learner_digest()},
        "fused_learner_digests": {semantics.cpu_kind(): learner_digest("fused")},
    }


@pytest.fixture(scope="module")
def stored_and_now() -> tuple[dict, dict]:
    return json.loads(GOLDEN.read_text()), current()


def test_behaviour_changes_come_with_a_semantics_bump(stored_and_now):
    stored, now = stored_and_now
    versions, digests = stored["versions"], stored["digests"]
    assert now["versions"] == versions, (
        f"lcbench.semantics is {now['versions']}, {GOLDEN.name} records {versions}: after a bump,"
        " regenerate the golden digests (python tests/test_semantics.py --write) in the same"
        " commit"
    )
    assert now["digests"]["env"] == digests["env"], (
        "the environment's laps changed but lcbench.semantics.ENV did not: bump it (and rerun"
        " what it invalidates) or undo the change"
    )
    assert now["digests"]["training"] == digests["training"], (
        "a training run changed although neither the env's laps nor the learner's updates did"
        " (the training loop?): bump lcbench.semantics.LEARNER"
    )


@pytest.mark.parametrize("digests", ["learner_digests", "fused_learner_digests"])
def test_learner_changes_come_with_a_semantics_bump(stored_and_now, digests):
    from lcbench.semantics import cpu_kind

    stored, now = stored_and_now
    recorded = stored.get(digests, {})
    if cpu_kind() not in recorded:
        pytest.skip(
            f"no learner digest recorded for this CPU kind ({cpu_kind()!r}; recorded:"
            f" {', '.join(recorded)}): record it with python tests/test_semantics.py --write"
        )
    assert now[digests][cpu_kind()] == recorded[cpu_kind()], (
        "the learner's updates changed but lcbench.semantics.LEARNER did not: bump it"
    )


def write() -> dict:
    """The current digests; other CPU kinds' learner digests kept if the versions did not move."""
    now = current()
    if GOLDEN.exists():
        stored = json.loads(GOLDEN.read_text())
        if stored["versions"] == now["versions"]:
            for digests in ("learner_digests", "fused_learner_digests"):
                now[digests] = {**stored.get(digests, {}), **now[digests]}
    GOLDEN.parent.mkdir(exist_ok=True)
    GOLDEN.write_text(json.dumps(now, indent=2) + "\n")
    return now


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_semantics.py --write")
    write()
    print(GOLDEN.read_text())
