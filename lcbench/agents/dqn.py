"""DQN training on TorchRL, as in PAPER.md: one gradient update per decision.

Read top to bottom: `DQNAgent` holds the learner (QValueActor, DQNLoss with a delayed target
network, HardUpdate, Adam, the replay memory); `train_dqn` runs a TorchRL `Collector` one frame
at a time, stores each transition, updates once the memories hold a batch, and hands a
checkpoint plus the episodes it covers to the caller every few episodes.
"""

from __future__ import annotations

import ctypes
import random
import time
from collections.abc import Callable
from dataclasses import dataclass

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


class DQNAgent:
    """The learner: online and target Q-networks, loss, optimizer, memories, counters."""

    def __init__(self, agent_cfg: dict) -> None:
        self.cfg = agent_cfg
        self.actor = make_actor()
        self.loss = LeanDQNLoss(self.actor)  # DQNLoss, bitwise, without its TensorDict plumbing
        self.loss.make_value_estimator(gamma=agent_cfg["gamma"])
        self.target_updater = HardUpdate(
            self.loss, value_network_update_interval=agent_cfg["target_update_every"]
        )
        # fused: one kernel for all parameters, ~0.5 ms less per update on one core
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=agent_cfg["lr"], fused=True)
        self.memory = Memory(
            agent_cfg["memory_size"], agent_cfg["batch_size"], two=agent_cfg["two_memories"]
        )
        self.epsilon_of = make_schedule(agent_cfg["epsilon"])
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


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt parameters, from glibc's malloc.h


def retain_freed_memory() -> None:
    """Ask glibc's malloc to keep freed memory instead of handing it back to the kernel.

    An update allocates and frees tensors of a few hundred kB; with glibc's default
    thresholds they come from fresh mmaps or a re-grown heap, ~150 page faults (~0.2-0.4 ms
    of CPU) per update. Only where and how memory is obtained changes, not any arithmetic.
    Does nothing on other C libraries.
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(M_MMAP_THRESHOLD, 32 << 20)  # glibc's maximum on 64-bit
        libc.mallopt(M_TRIM_THRESHOLD, 256 << 20)
    except (OSError, AttributeError):
        pass


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@dataclass
class Timing:
    """Wall time by part of a training run, for `make bench`."""

    simulation: float = 0.0
    collector: float = 0.0  # TorchRL plumbing (collector, policy, buffers), simulation excluded
    update: float = 0.0  # sampling, loss, backward, Adam step, target copy
    checkpoint: float = 0.0  # building the checkpoint and the caller's saving and logging
    total: float = 0.0
    cpu: float = 0.0  # process CPU time: steadier than wall time on a shared machine
    update_cpu: float = 0.0
    decisions: int = 0
    updates: int = 0

    def as_dict(self) -> dict:
        parts = ("simulation", "collector", "update", "checkpoint")
        other = self.total - sum(getattr(self, p) for p in parts)
        return {
            "decisions": self.decisions,
            "updates": self.updates,
            "seconds": self.total,
            "cpu_seconds": self.cpu,
            "decisions_per_s": self.decisions / self.total if self.total else 0.0,
            "decisions_per_cpu_s": self.decisions / self.cpu if self.cpu else 0.0,
            "update_ms": 1e3 * self.update / self.updates if self.updates else 0.0,
            "update_cpu_ms": 1e3 * self.update_cpu / self.updates if self.updates else 0.0,
            **{f"share_{p}": getattr(self, p) / self.total for p in parts if self.total},
            "share_other": other / self.total if self.total else 0.0,
        }


# on_checkpoint(checkpoint, new_episode_records) -> None: save it, then log the records.
CheckpointFn = Callable[[dict, list[dict]], None]


def train_dqn(
    cfg: dict,
    on_checkpoint: CheckpointFn,
    resume: dict | None = None,
    progress: bool = True,
) -> tuple[DQNAgent, list[dict], dict]:
    """Train for `cfg.train.episodes`; returns (agent, episode records, timing).

    `resume` is a checkpoint from a previous call with the same config: the run continues at
    the episode after it, from the same networks, memories, counters and RNG states, so it
    produces exactly the episodes the uninterrupted run would have.
    """
    torch.set_num_threads(cfg["threads"])
    retain_freed_memory()
    seed_everything(cfg["seed"])
    agent = DQNAgent(cfg["agent"])
    records: list[dict] = []
    episode = 0
    if resume is not None:
        agent.load_state_dict(resume["agent"])
        records = list(resume["records"])
        episode = resume["episode"]
    episodes = cfg["train"]["episodes"]
    timing = Timing()
    if episode >= episodes:
        return agent, records, timing.as_dict()

    t_start, cpu_start = time.perf_counter(), time.process_time()
    decisions_before, updates_before = agent.decisions, agent.updates
    env, seeded = make_torchrl_env(cfg["env"], cfg["seed"], "train", first_episode=episode)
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
    t_frame = time.perf_counter()
    for td in collector:
        t_got = time.perf_counter()
        timing.collector += t_got - t_frame
        agent.decisions += 1
        agent.memory.add(td)
        if agent.memory.ready():
            t_update, cpu_update = time.perf_counter(), time.process_time()
            losses.append(agent.update())
            timing.update += time.perf_counter() - t_update
            timing.update_cpu += time.process_time() - cpu_update
        timing.collector += time.perf_counter() - t_got  # the memory's TorchRL buffers
        agent.explore.eps.fill_(agent.epsilon(episode))

        if bool(td["next", "done"]):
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
            bar.update(1)
            recent = records[-10:]
            bar.set_postfix(
                eps=f"{record['epsilon']:.3f}",
                speed_mph_last10=f"{np.mean([r['avg_speed_mph'] for r in recent]):.1f}",
                lane_changes_last10=f"{np.mean([r['lane_changes'] for r in recent]):.1f}",
            )
            if episode % cfg["train"]["checkpoint_every"] == 0 or episode == episodes:
                t_ck = time.perf_counter()
                on_checkpoint(make_checkpoint(agent, records, episode), pending)
                pending = []
                timing.checkpoint += time.perf_counter() - t_ck
            if episode == episodes:
                break
        t_frame = time.perf_counter()
    collector.shutdown()
    bar.close()
    timing.total = time.perf_counter() - t_start
    timing.cpu = time.process_time() - cpu_start
    timing.simulation = seeded.sim_seconds - sim_before
    timing.collector -= timing.simulation + timing.update
    timing.decisions = agent.decisions - decisions_before
    timing.updates = agent.updates - updates_before
    return agent, records, timing.as_dict()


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
