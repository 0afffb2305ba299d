"""Replay memories of K agents: the code's two memories each (lane changes, keeping the lane).

Each field of each memory is one (K, capacity, ...) tensor, so one index operation stores or
gathers the transitions of all K agents. TorchRL's replay buffers hold one memory of one agent
each and index a TensorDict per sample: K x 2 of them would cost K x 2 calls per step where
this costs a few. Each agent samples with its own generator, so its draws do not depend on how
many agents share the process. Checkpoints hold an agent's filled rows only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

FIELDS = {  # name -> (shape of one transition's value, dtype)
    "grid": ((45, 3), torch.float32),
    "ego": ((3,), torch.float32),
    "action": ((), torch.int64),
    "reward": ((), torch.float32),
    "next_grid": ((45, 3), torch.float32),
    "next_ego": ((3,), torch.float32),
    "terminated": ((), torch.bool),
}


@dataclass
class Transitions:
    """One transition per agent (K rows), or a sampled batch per agent (K, B)."""

    grid: torch.Tensor
    ego: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_grid: torch.Tensor
    next_ego: torch.Tensor
    terminated: torch.Tensor

    def slice(self, start: int, stop: int) -> Transitions:
        """Transitions start..stop of each agent's batch (dim 1)."""
        return Transitions(**{f: getattr(self, f)[:, start:stop] for f in FIELDS})


class StackedMemory:
    """K agents' memories. With `two`, a transition whose action asked for a lane change (1 or
    2) goes to the lane-change memory, the rest to the keep-lane one, and a batch is half from
    each, so rare lane changes are not drowned out; else one uniform memory."""

    def __init__(
        self, agents: int, size: int, batch_size: int, two: bool = True, device="cpu"
    ) -> None:
        self.agents, self.size, self.device = agents, size, torch.device(device)
        self.names = ("lane_change", "keep_lane") if two else ("all",)
        self.per = batch_size // len(self.names)
        self.data = {
            name: {
                f: torch.zeros(agents, size, *shape, dtype=dtype, device=self.device)
                for f, (shape, dtype) in FIELDS.items()
            }
            for name in self.names
        }
        zeros = {"dtype": torch.int64, "device": self.device}
        self.count = {name: torch.zeros(agents, **zeros) for name in self.names}
        self.cursor = {name: torch.zeros(agents, **zeros) for name in self.names}

    def add(self, t: Transitions, agents: torch.Tensor) -> None:
        """Store t's row k for each agent k in `agents` (a 1-D index tensor)."""
        for name in self.names:
            if name == "all":
                chosen = agents
            else:
                lane_change = t.action[agents] != 0
                chosen = agents[lane_change if name == "lane_change" else ~lane_change]
            if not len(chosen):
                continue
            rows = self.cursor[name][chosen]
            for field, column in self.data[name].items():
                column[chosen, rows] = getattr(t, field)[chosen]
            self.cursor[name][chosen] = (rows + 1) % self.size
            self.count[name][chosen] = torch.clamp(self.count[name][chosen] + 1, max=self.size)

    def ready(self) -> torch.Tensor:
        """(K,) True for the agents whose every memory holds its share of a batch."""
        ok = torch.ones(self.agents, dtype=torch.bool, device=self.device)
        for name in self.names:
            ok &= self.count[name] >= self.per
        return ok

    def sample(self, ready: torch.Tensor, generators: list[torch.Generator]) -> Transitions:
        """A batch (K, batch) per agent: each ready agent draws, with its own generator,
        uniformly with replacement from each memory; the others get row 0 (to be masked).
        The draws are made on CPU (the generators'), then the indices go to the device."""
        parts = []
        agent = torch.arange(self.agents, device=self.device).unsqueeze(1)
        for name in self.names:
            index = torch.zeros(self.agents, self.per, dtype=torch.int64)
            counts = self.count[name].tolist()
            for k in ready.nonzero().flatten().tolist():
                index[k] = torch.randint(counts[k], (self.per,), generator=generators[k])
            index = index.to(self.device)
            parts.append({f: column[agent, index] for f, column in self.data[name].items()})
        return Transitions(**{f: torch.cat([p[f] for p in parts], dim=1) for f in FIELDS})

    def __len__(self) -> int:
        return int(sum(c.sum() for c in self.count.values()))

    def state_dict(self, agent: int) -> dict:
        """An agent's memories: the filled rows (as plain tensors), count and cursor."""
        out = {}
        for name in self.names:
            n = int(self.count[name][agent])
            out[name] = {
                "data": {
                    f: column[agent, :n].to("cpu", copy=True)
                    for f, column in self.data[name].items()
                },
                "count": n,
                "cursor": int(self.cursor[name][agent]),
            }
        return out

    def load_state_dict(self, agent: int, state: dict) -> None:
        for name in self.names:
            s = state[name]
            for field, column in self.data[name].items():
                column[agent].zero_()
                column[agent, : s["count"]] = s["data"][field]
            self.count[name][agent] = s["count"]
            self.cursor[name][agent] = s["cursor"]
