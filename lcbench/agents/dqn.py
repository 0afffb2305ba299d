"""DQN as in docs/paper.md, for K agents (one per seed) trained in lockstep in one process.

Read top to bottom: `DQNLearner` holds K agents: their online and target networks (one flat
tensor each, `StackedQNet`), Adam moments, replay memories and random streams, and makes one
forward pass to act and one batched update for all of them. `train_dqn` drives K laps
(`lcbench.env.laps`), one decision per lap per step: act, step, store, update, and at the end
of an agent's episode its record and, every few episodes, its checkpoint.

Each agent's results do not depend on K or on which seeds share the process (tested bitwise):
its network starts from its own seed, it draws exploration and replay samples from its own
generators, and every operation that mixes agents is elementwise or a batched matrix product
that treats each agent's slice alone. K = 1 is the single-seed run.

`device` (cpu or cuda) is where the learner's tensors live: parameters, Adam's moments, the
memories, and the observations it acts on and learns from. The random streams stay CPU
generators on every device, so an agent draws the same exploration and replay indices anywhere.

TorchRL's parts used: its TD(0) return and distance loss (the arithmetic of `DQNLoss`), and
`QValueActor` for the greedy policy of a trained network. Its collector and replay buffers are
not: the collector's per-frame TensorDict plumbing cost ~1.5 ms per decision (as much as the
simulation) and cannot hold back the lap of an agent that is done; the buffers hold one memory
of one agent each (see `lcbench.agents.replay`).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable

import numpy as np
import torch
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value.functional import td0_return_estimate
from tqdm import tqdm

from lcbench.agents.epsilon import Epsilon
from lcbench.agents.network import LaneChangeQNet, StackedQNet, make_actor, packed, unpacked
from lcbench.agents.optim import StackedAdam
from lcbench.agents.replay import ROW_DTYPE, StackedMemory, Transitions
from lcbench.config import AgentConfig, Config, pool_mismatch
from lcbench.env.laps import make_laps
from lcbench.errors import ConfigError
from lcbench.names import EPISODE_INFO
from lcbench.timing import Stopwatch

CHECKPOINT_FORMAT = 2


class Diverged(RuntimeError):
    """An agent's loss or weights stopped being finite; the message is one line."""


def stream_seed(seed: int, stream: str) -> int:
    """A seed for one of an agent's random streams, distinct per (seed, stream)."""
    digest = hashlib.sha256(f"lcbench:{seed}:{stream}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2**63 - 1)


def _init_net(seed: int, network: str) -> LaneChangeQNet:
    """The network of the agent with this seed, initialised from the seed (as torch does, or
    as Keras does for the Keras network), on CPU whatever the learner's device."""
    with torch.random.fork_rng(devices=[]), torch.device("cpu"):
        torch.manual_seed(seed)
        return LaneChangeQNet(network)


class DQNLearner:
    """K DQN agents: networks, target networks, Adam, memories, random streams, counters."""

    def __init__(self, cfg: AgentConfig, seeds: list[int], device: str = "cpu") -> None:
        self.cfg, self.seeds, self.device = cfg, list(seeds), torch.device(device)
        k = len(self.seeds)
        nets = [_init_net(s, cfg.network) for s in self.seeds]  # initialised on CPU, as ever
        modes = {"precision": cfg.precision, "kernels": cfg.kernels}
        self.online = StackedQNet.from_nets(nets, device=self.device, **modes)
        self.target = StackedQNet(self.online.flat.clone(), False, cfg.network, **modes)
        self.adam = StackedAdam(self.online.flat, cfg.lr, fused=cfg.kernels == "fused")
        self.memory = StackedMemory(
            k, cfg.memory_size, cfg.batch_size, cfg.two_memories, device=self.device
        )
        self.explore_rng = [torch.Generator().manual_seed(stream_seed(s, "explore")) for s in seeds]
        self.replay_rng = [torch.Generator().manual_seed(stream_seed(s, "replay")) for s in seeds]
        self.exploration = [Epsilon(cfg.epsilon) for _ in seeds]
        self.updates = [0] * k  # gradient steps
        self.decisions = [0] * k
        self.target_counter = [0] * k  # rounds (decisions with updates) since the last copy

    def __len__(self) -> int:
        return len(self.seeds)

    def epsilon(self, agent: int) -> float:
        return self.exploration[agent].current()

    @torch.no_grad()
    def act(self, grid: torch.Tensor, ego: torch.Tensor, eps: list[float | None]):
        """epsilon-greedy actions (one per agent; None where eps is None) from one forward
        pass over every agent's network, each on its own observation grid[k], ego[k] (on the
        learner's device). Each agent's draws come first and the pass draws nothing, so it is
        skipped when every acting agent explores (a fifth of a paper run's decisions at K = 1)."""
        explored: dict[int, int | None] = {}
        for agent, epsilon in enumerate(eps):
            if epsilon is None:
                continue
            g = self.explore_rng[agent]
            explore = float(torch.rand((), generator=g)) < epsilon
            random_action = int(torch.randint(3, (), generator=g))
            explored[agent] = random_action if explore else None
        if None in explored.values():
            greedy = self.online(grid.unsqueeze(1), ego.unsqueeze(1)).argmax(-1).flatten().tolist()
            explored = {a: greedy[a] if r is None else r for a, r in explored.items()}
        return [explored.get(agent) for agent in range(len(eps))]

    def store(self, transitions: Transitions, agents: list[int]) -> None:
        """Store each agent's row of `transitions` (on the learner's device)."""
        self.memory.add(transitions, agents)
        self._stored(agents)

    def store_rows(self, rows: np.ndarray, agents: list[int]) -> None:
        """`store` of the K transitions as numpy records (`ROW_DTYPE`): the training loop's,
        built from the laps' observations with no torch call per field."""
        packed = torch.from_numpy(rows.view(np.uint8).reshape(len(rows), -1)).to(self.device)
        self.memory.add_rows(packed, rows["action"].tolist(), agents)
        self._stored(agents)

    def _stored(self, agents: list[int]) -> None:
        for agent in agents:
            self.decisions[agent] += 1

    def update(self, agents: list[int], episodes: list[int] | None = None) -> dict[int, float]:
        """One round of updates for each of `agents` whose memories hold a batch: draw
        `batch_size` transitions, take `updates_per_decision` gradient steps on consecutive
        slices of them, then advance epsilon (by each agent's current episode) and the target
        copy once; the mean loss."""
        return self.learn(self.draw(agents), episodes)

    def draw(self, agents: list[int]) -> tuple[torch.Tensor, Transitions | None]:
        """Which of `agents` update this round (their memories hold a batch) and their batch
        (None if none does); the first half of `update`, timed apart as memory work."""
        flags = self.memory.ready_flags(agents)
        ready = torch.tensor(flags, dtype=torch.bool, device=self.device)
        if not any(flags):
            return ready, None
        return ready, self.memory.sample(ready, self.replay_rng)

    def learn(
        self, drawn: tuple[torch.Tensor, Transitions | None], episodes: list[int] | None = None
    ) -> dict[int, float]:
        """The second half of `update`: the round's gradient steps on a `draw`."""
        ready, batch = drawn
        if batch is None:
            return {}
        episodes = episodes if episodes is not None else [0] * len(self)
        steps = self.cfg.updates_per_decision
        size = self.cfg.batch_size // steps
        targets = self._targets(batch)  # the target network is fixed for the whole round
        losses = sum(
            self._step(
                batch.slice(i * size, (i + 1) * size), targets[:, i * size : (i + 1) * size], ready
            )
            for i in range(steps)
        )
        stepped = ready.nonzero().flatten().tolist()
        due = torch.zeros(len(self), dtype=torch.bool, device=self.device)
        for agent in stepped:
            self.updates[agent] += steps
            self.exploration[agent].after_round(episodes[agent])
            self.target_counter[agent] += 1
            if self.target_counter[agent] == self.cfg.target_update_every:
                self.target_counter[agent] = 0
                due[agent] = True
        if due.any():
            self.target.copy_from(self.online, due)
        values = (losses / steps).tolist()
        return {agent: values[agent] for agent in stepped}

    @torch.no_grad()
    def _targets(self, batch: Transitions) -> torch.Tensor:
        """TD(0) targets (K, B) of a drawn batch, from one pass of the target network (it does
        not change within a round, so a round's steps share it)."""
        next_q = self.target(batch.next_grid, batch.next_ego).max(-1).values
        return td0_return_estimate(
            self.cfg.gamma, next_q, batch.reward, terminated=batch.terminated
        )

    def _step(self, batch: Transitions, target: torch.Tensor, ready: torch.Tensor) -> torch.Tensor:
        """One gradient step of the ready agents on their batch; each agent's loss (K,)."""
        q = self.online(batch.grid, batch.ego)
        q = q.gather(-1, batch.action.unsqueeze(-1)).squeeze(-1)
        loss = distance_loss(q, target, "l2").mean(-1)  # (K,): each agent's mean over its batch
        params = list(self.online.params.values())
        grads = torch.autograd.grad(loss[ready].sum(), params)
        self.adam.step(self.online.flat_grad(grads), ready)
        return loss.detach()

    def finite(self, agent: int) -> bool:
        return bool(torch.isfinite(self.online.flat[agent]).all())

    def q_network(self, agent: int) -> dict:
        """The agent's greedy network as a TorchRL QValueActor's state dict (checkpoints)."""
        return make_actor(self.online.to_net(agent)).state_dict()

    def state_dict(self, agent: int) -> dict:
        """Agent's state as CPU tensors (copies), whatever the device: checkpoints load anywhere.
        Parameter-sized rows go in packed (no padding), as checkpoints always held them."""
        adam = self.adam.state_dict(agent)
        for key in ("exp_avg", "exp_avg_sq"):
            adam[key] = self._packed(adam[key])
        return {
            "online": self._packed(self.online.flat[agent]),
            "target": self._packed(self.target.flat[agent]),
            "adam": adam,
            "memory": self.memory.state_dict(agent),
            "rng": {
                "explore": self.explore_rng[agent].get_state(),
                "replay": self.replay_rng[agent].get_state(),
            },
            "updates": self.updates[agent],
            "decisions": self.decisions[agent],
            "target_counter": self.target_counter[agent],
            "epsilon": self.exploration[agent].state_dict(),
        }

    def load_state_dict(self, agent: int, state: dict) -> None:
        with torch.no_grad():
            self.online.flat[agent] = self._unpacked(state["online"])
            self.target.flat[agent] = self._unpacked(state["target"])
        adam = dict(state["adam"])
        for key in ("exp_avg", "exp_avg_sq"):
            adam[key] = self._unpacked(adam[key])
        self.adam.load_state_dict(agent, adam)
        self.memory.load_state_dict(agent, state["memory"])
        self.explore_rng[agent].set_state(state["rng"]["explore"])
        self.replay_rng[agent].set_state(state["rng"]["replay"])
        self.updates[agent] = state["updates"]
        self.decisions[agent] = state["decisions"]
        self.target_counter[agent] = state["target_counter"]
        self.exploration[agent].load_state_dict(state["epsilon"])

    def _packed(self, row: torch.Tensor) -> torch.Tensor:
        return packed(_cpu(row), self.cfg.network)

    def _unpacked(self, values: torch.Tensor) -> torch.Tensor:
        return unpacked(values, self.cfg.network).to(self.device)


def _cpu(tensor: torch.Tensor) -> torch.Tensor:
    """A CPU copy (on CPU: a clone, as `.cpu()` alone would alias)."""
    return tensor.detach().to("cpu", copy=True)


# Where a job's time goes, timed apart in `train_dqn`: acting (observations to tensors, the
# forward pass, epsilon) and memory (storing, drawing batches) are logged together as
# `plumbing` (perf/share_plumbing), and apart as perf/share_acting and perf/share_memory.
PARTS = ("simulation", "acting", "memory", "update", "checkpoint")


def timing_summary(watch: Stopwatch, decisions: int, updates: int, agents: int) -> dict:
    """What one agent's run logs about its cost (`perf/*`): its share (1 / agents) of the job's
    time, its own decisions and updates, and the job's shares of time per part."""
    total, cpu = watch.wall["total"], watch.cpu["total"]
    parts = {p: watch.wall[p] for p in PARTS}
    other = total - sum(parts.values())
    parts["plumbing"] = parts["acting"] + parts["memory"]
    seconds, cpu_seconds = total / agents, cpu / agents
    return {
        "agents": agents,
        "decisions": decisions,
        "updates": updates,
        "seconds": seconds,
        "cpu_seconds": cpu_seconds,
        "decisions_per_s": decisions / seconds if seconds else 0.0,
        "decisions_per_cpu_s": decisions / cpu_seconds if cpu_seconds else 0.0,
        "update_ms": 1e3 * watch.wall["update"] / agents / updates if updates else 0.0,
        "update_cpu_ms": 1e3 * watch.cpu["update"] / agents / updates if updates else 0.0,
        **{f"share_{p}": parts[p] / total for p in (*PARTS, "plumbing") if total},
        "share_other": other / total if total else 0.0,
        **{f"cpu_share_{p}": watch.cpu[p] / cpu for p in PARTS if cpu},
    }


# on_checkpoint(agent, checkpoint, new_episode_records): save it, then log the records.
CheckpointFn = Callable[[int, dict, list[dict]], None]
# on_done(agent, error or None): the agent finished its episodes, or stopped on an error.
DoneFn = Callable[[int, Exception | None], None]


def train_dqn(
    cfgs: list[Config],
    on_checkpoint: CheckpointFn,
    resumes: list[dict | None] | None = None,
    progress: bool = True,
    on_done: DoneFn | None = None,
    watch: Stopwatch | None = None,
) -> tuple[DQNLearner, list[list[dict]], list[dict]]:
    """Train one agent per config for `train.episodes` each; returns (learner, episode
    records and timing per agent). The configs differ in their seed, and may differ in their
    method and the ego's reward and rules (`lcbench.config.pool_mismatch`): each lap is driven
    with its agent's env config, on one road and one traffic core.
    `watch` (the bench's) receives the job's time by part (`PARTS`).

    `resumes[k]` is agent k's checkpoint from an earlier call: it continues at the episode
    after it, from the same networks, memories, counters and random streams, so it produces
    exactly the episodes the uninterrupted run would have.
    """
    mismatch = pool_mismatch(cfgs)
    if mismatch is not None:
        raise ConfigError(mismatch)
    base, k_agents = cfgs[0], len(cfgs)
    resumes = resumes or [None] * k_agents
    learner = DQNLearner(base.agent, [c.seed for c in cfgs], base.device)
    device = learner.device
    records: list[list[dict]] = [[] for _ in cfgs]
    episode = [0] * k_agents
    for agent, state in enumerate(resumes):
        if state is not None:
            learner.load_state_dict(agent, state["agent"])
            records[agent] = list(state["records"])
            episode[agent] = state["episode"]
    episodes = base.train.episodes
    watch = watch if watch is not None else Stopwatch()
    before = [(learner.decisions[a], learner.updates[a]) for a in range(k_agents)]
    first = list(episode)  # each agent's first episode in this call (its training segment)

    def segment(a: int) -> dict:
        """Agent a's segment so far, for its checkpoint: a later call resumed from that
        checkpoint logs it, since this call may not live to (`train_stages`)."""
        done = learner.decisions[a] - before[a][0], learner.updates[a] - before[a][1]
        return {
            "first_episode": first[a],
            "perf": timing_summary(watch.so_far(), *done, k_agents),
        }

    with watch("total"):
        active = [e < episodes for e in episode]
        with watch("simulation"):
            laps = make_laps([c.env for c in cfgs], learner.seeds, "train")
            obs = [laps.reset(a, episode[a])[0] if active[a] else None for a in range(k_agents)]
        bar = tqdm(
            total=episodes * k_agents,
            initial=sum(episode),
            desc="train",
            leave=False,
            disable=not progress,
        )
        returns, losses = [0.0] * k_agents, [[] for _ in cfgs]
        pending: list[list[dict]] = [[] for _ in cfgs]
        blank = {"grid": np.ones((45, 3), np.float32), "ego": np.zeros(3, np.float32)}
        while any(active):
            with watch("acting"):
                seen = [o if o is not None else blank for o in obs]
                grid = torch.from_numpy(np.stack([o["grid"] for o in seen])).to(device)
                ego = torch.from_numpy(np.stack([o["ego"] for o in seen])).to(device)
                eps = [learner.epsilon(a) if active[a] else None for a in range(k_agents)]
                actions = learner.act(grid, ego, eps)
            with watch("simulation"):
                steps = laps.step(actions)
            with watch("memory"):
                now = [a for a in range(k_agents) if active[a]]
                next_obs = [s[0] if s is not None else blank for s in steps]
                learner.store_rows(_rows(seen, actions, steps, next_obs), now)
                drawn = learner.draw(now)
            with watch("update"):
                step_losses = learner.learn(drawn, episode)
            for a in now:
                next_o, reward, terminated, truncated, info = steps[a]
                returns[a] += float(reward)
                if a in step_losses:
                    if not math.isfinite(step_losses[a]):
                        _stop(a, active, on_done, learner, episode[a], step_losses[a])
                        continue
                    losses[a].append(step_losses[a])
                obs[a] = next_o
                if not (terminated or truncated):
                    continue
                # end of agent a's episode: its record, then the next lap or the end
                record = {
                    "episode": episode[a],
                    **{name: float(info[key]) for name, key in EPISODE_INFO.items()},
                    "return": returns[a],
                    "epsilon": learner.epsilon(a),
                    "updates": learner.updates[a],
                    "loss": float(np.mean(losses[a])) if losses[a] else None,
                }
                records[a].append(record)
                pending[a].append(record)
                episode[a] += 1
                returns[a], losses[a] = 0.0, []
                bar.update(1)
                _show(bar, records, episode)
                if episode[a] % base.train.checkpoint_every == 0 or episode[a] == episodes:
                    if not learner.finite(a):
                        _stop(a, active, on_done, learner, episode[a], float("nan"))
                        continue
                    with watch("checkpoint"):
                        checkpoint = make_checkpoint(learner, a, records[a], episode[a], segment(a))
                        on_checkpoint(a, checkpoint, pending[a])
                    pending[a] = []
                if episode[a] == episodes:
                    active[a] = False
                    if on_done is not None:
                        on_done(a, None)
                else:
                    with watch("simulation"):
                        obs[a] = laps.reset(a, episode[a])[0]
        laps.close()
        bar.close()
    timings = [
        timing_summary(
            watch,
            learner.decisions[a] - before[a][0],
            learner.updates[a] - before[a][1],
            k_agents,
        )
        for a in range(k_agents)
    ]
    return learner, records, timings


def _rows(obs, actions, steps, next_obs) -> np.ndarray:
    """The K transitions of a decision as memory rows (an agent sitting out: zeros)."""
    rows = np.zeros(len(actions), ROW_DTYPE)
    rows["grid"] = [o["grid"] for o in obs]
    rows["ego"] = [o["ego"] for o in obs]
    rows["action"] = [a if a is not None else 0 for a in actions]
    rows["reward"] = [s[1] if s is not None else 0.0 for s in steps]
    rows["next_grid"] = [o["grid"] for o in next_obs]
    rows["next_ego"] = [o["ego"] for o in next_obs]
    rows["terminated"] = [bool(s[2]) if s is not None else False for s in steps]
    return rows


def _stop(agent, active, on_done, learner: DQNLearner, episode: int, value: float) -> None:
    """Take a diverged agent out of the job; the caller marks its run FAILED."""
    active[agent] = False
    error = Diverged(
        f"seed {learner.seeds[agent]} diverged in episode {episode} at update "
        f"{learner.updates[agent]}: loss or weights = {value}; its run stops (lower agent.lr?)"
    )
    if on_done is None:
        raise error
    on_done(agent, error)


def _show(bar: tqdm, records: list[list[dict]], episode: list[int]) -> None:
    recent = [r for rs in records for r in rs[-10:]]
    if recent:
        bar.set_postfix(
            episode=min(episode),
            speed_mph_last10=f"{np.mean([r['avg_speed_mph'] for r in recent]):.1f}",
            lane_changes_last10=f"{np.mean([r['lane_changes'] for r in recent]):.1f}",
        )


def make_checkpoint(
    learner: DQNLearner, agent: int, records: list[dict], episode: int, segment: dict | None = None
) -> dict:
    """Everything agent's resumed run depends on, loadable with `torch.load(weights_only=True)`;
    `segment` (first episode and cost so far of the training call that made it) if given."""
    checkpoint = {
        "format": CHECKPOINT_FORMAT,
        "episode": episode,
        "agent": learner.state_dict(agent),
        "records": [dict(r) for r in records],
        "q_network": learner.q_network(agent),
    }
    if segment is not None:
        checkpoint["segment"] = segment
    return checkpoint
