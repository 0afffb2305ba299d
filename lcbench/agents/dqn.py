"""DQN training on TorchRL, as in docs/paper.md: one gradient update per decision.

Read top to bottom: `DQNAgent` holds the learner (QValueActor, DQNLoss with a delayed target
network, HardUpdate, Adam, the replay memory); `train_dqn` runs a TorchRL `Collector` one frame
at a time, stores each transition, updates once the memories hold a batch, and hands a
checkpoint plus the episodes it covers to the caller every few episodes.
"""

from __future__ import annotations

import random
from collections.abc import Callable

import numpy as np
import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType
from torchrl.modules import EGreedyModule
from torchrl.objectives import HardUpdate
from tqdm import tqdm

from lcbench.agents.envs import episode_metrics, make_torchrl_env
from lcbench.agents.epsilon import make_schedule
from lcbench.agents.loss import LeanDQNLoss
from lcbench.agents.network import make_actor
from lcbench.agents.replay import Memory
from lcbench.config import AgentConfig, Config
from lcbench.timing import Stopwatch


class DQNAgent:
    """The learner: online and target Q-networks, loss, optimizer, memories, counters."""

    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self.actor = make_actor()
        self.loss = LeanDQNLoss(self.actor)  # DQNLoss, bitwise, without its TensorDict plumbing
        self.loss.make_value_estimator(gamma=cfg.gamma)
        self.target_updater = HardUpdate(
            self.loss, value_network_update_interval=cfg.target_update_every
        )
        # fused: one kernel for all parameters, ~0.5 ms less per update on one core
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr, fused=True)
        self.memory = Memory(cfg.memory_size, cfg.batch_size, two=cfg.two_memories)
        self.epsilon_of = make_schedule(cfg.epsilon)
        self.explore = EGreedyModule(self.actor.spec, eps_init=1.0, eps_end=1.0)
        self.policy = TensorDictSequential(self.actor, self.explore)
        self.updates = 0
        self.decisions = 0

    def epsilon(self, episode: int) -> float:
        return self.epsilon_of(self.updates, episode)

    def update(self) -> float:
        """One gradient step on a batch from the memories; the target pass has no gradient."""
        batch = self.memory.sample()
        loss = self.loss(batch)["loss"]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.target_updater.step()
        self.updates += 1
        return float(loss.detach())

    def state_dict(self) -> dict:
        return {
            "loss_module": self.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "target_counter": self.target_updater.counter,
            "memory": self.memory.state_dict(),
            "updates": self.updates,
            "decisions": self.decisions,
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss_module"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.target_updater.counter = state["target_counter"]
        self.memory.load_state_dict(state["memory"])
        self.updates = state["updates"]
        self.decisions = state["decisions"]


def rng_state() -> dict:
    """Python, numpy and torch RNG states in a form `torch.load(weights_only=True)` accepts."""
    np_state = np.random.get_state()
    return {
        "python": random.getstate(),
        "numpy": [np_state[0], torch.from_numpy(np_state[1].copy()), *np_state[2:]],
        "torch": torch.get_rng_state(),
    }


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, keys.numpy(), *rest))
    torch.set_rng_state(state["torch"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


PARTS = ("simulation", "collector", "update", "checkpoint")


def timing_summary(watch: Stopwatch, decisions: int, updates: int) -> dict:
    """What a training segment logs about its cost (`perf/*`): rates, per-update cost and the
    share of its wall time per part (`collector` is TorchRL's plumbing, simulation excluded)."""
    total, cpu = watch.wall["total"], watch.cpu["total"]
    parts = {p: watch.wall[p] for p in PARTS}
    parts["collector"] -= parts["simulation"]  # the collector's wall time holds the env's steps
    other = total - sum(parts.values())
    return {
        "decisions": decisions,
        "updates": updates,
        "seconds": total,
        "cpu_seconds": cpu,
        "decisions_per_s": decisions / total if total else 0.0,
        "decisions_per_cpu_s": decisions / cpu if cpu else 0.0,
        "update_ms": 1e3 * watch.wall["update"] / updates if updates else 0.0,
        "update_cpu_ms": 1e3 * watch.cpu["update"] / updates if updates else 0.0,
        **{f"share_{p}": parts[p] / total for p in PARTS if total},
        "share_other": other / total if total else 0.0,
    }


# on_checkpoint(checkpoint, new_episode_records) -> None: save it, then log the records.
CheckpointFn = Callable[[dict, list[dict]], None]


def train_dqn(
    cfg: Config,
    on_checkpoint: CheckpointFn,
    resume: dict | None = None,
    progress: bool = True,
) -> tuple[DQNAgent, list[dict], dict]:
    """Train for `cfg.train.episodes`; returns (agent, episode records, timing).

    `resume` is a checkpoint from a previous call with the same config: the run continues at
    the episode after it, from the same networks, memories, counters and RNG states, so it
    produces exactly the episodes the uninterrupted run would have.
    """
    seed_everything(cfg.seed)
    agent = DQNAgent(cfg.agent)
    records: list[dict] = []
    episode = 0
    if resume is not None:
        agent.load_state_dict(resume["agent"])
        records = list(resume["records"])
        episode = resume["episode"]
    episodes = cfg.train.episodes
    watch = Stopwatch()
    if episode >= episodes:
        return agent, records, timing_summary(watch, 0, 0)

    decisions_before, updates_before = agent.decisions, agent.updates
    with watch("total"):
        env, seeded = make_torchrl_env(cfg.env, cfg.seed, "train", first_episode=episode)
        collector = Collector(
            env,
            agent.policy,
            frames_per_batch=1,
            total_frames=-1,
            exploration_type=ExplorationType.RANDOM,
            auto_register_policy_transforms=False,  # the Q-network is not recurrent
        )
        if resume is not None:
            set_rng_state(resume["rng"])
        agent.explore.eps.fill_(agent.epsilon(episode))
        bar = tqdm(total=episodes, initial=episode, desc="train", disable=not progress, leave=False)
        losses, pending = [], []
        sim_before = seeded.sim_seconds
        frames = iter(collector)
        while episode < episodes:
            with watch("collector"):  # collect one decision (its simulation is split out below)
                td = next(frames)
                agent.decisions += 1
                agent.memory.add(td)  # store
            if agent.memory.ready():
                with watch("update"):
                    losses.append(agent.update())
            agent.explore.eps.fill_(agent.epsilon(episode))
            if not bool(td["next", "done"]):
                continue
            # end of episode: its record, epsilon for the next one, a checkpoint every few
            record = {
                "episode": episode,
                **episode_metrics(td["next", "episode_stats"]),
                "return": float(td["next", "episode_reward"]),
                "epsilon": agent.epsilon(episode),
                "updates": agent.updates,
                "loss": float(np.mean(losses)) if losses else None,
            }
            records.append(record)
            pending.append(record)
            episode += 1
            losses = []
            agent.explore.eps.fill_(agent.epsilon(episode))
            _show(bar, records)
            if episode % cfg.train.checkpoint_every == 0 or episode == episodes:
                with watch("checkpoint"):
                    on_checkpoint(make_checkpoint(agent, records, episode), pending)
                pending = []
        collector.shutdown()
        bar.close()
    watch.wall["simulation"] = seeded.sim_seconds - sim_before
    decisions, updates = agent.decisions - decisions_before, agent.updates - updates_before
    return agent, records, timing_summary(watch, decisions, updates)


def _show(bar: tqdm, records: list[dict]) -> None:
    recent = records[-10:]
    bar.update(1)
    bar.set_postfix(
        eps=f"{recent[-1]['epsilon']:.3f}",
        speed_mph_last10=f"{np.mean([r['avg_speed_mph'] for r in recent]):.1f}",
        lane_changes_last10=f"{np.mean([r['lane_changes'] for r in recent]):.1f}",
    )


def make_checkpoint(agent: DQNAgent, records: list[dict], episode: int) -> dict:
    """Everything a resumed run depends on, loadable with `torch.load(weights_only=True)`."""
    return {
        "format": 1,
        "episode": episode,
        "agent": agent.state_dict(),
        "records": [dict(r) for r in records],
        "rng": rng_state(),
        "q_network": agent.actor.state_dict(),
    }
