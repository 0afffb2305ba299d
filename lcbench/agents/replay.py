"""Replay memories of K agents: the code's two memories each (lane changes, keeping the lane).

Each memory is one (K, capacity, ROW_BYTES) byte tensor, a transition's fields side by side in
a row (`ROW`), so one copy stores a transition and one gather draws a batch of all K agents,
whatever the number of fields; `data[name][field]` are typed views of the fields. TorchRL's
replay buffers hold one memory of one agent each and index a TensorDict per sample: K x 2 of
them would cost K x 2 calls per step where this costs a few. Each agent samples with its own
generator, so its draws do not depend on how many agents share the process. Checkpoints hold an
agent's filled rows only, field by field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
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


def _row_layout() -> tuple[dict[str, tuple[int, int]], int]:
    """Each field's (first byte, bytes) in a memory row, widest elements first so every field
    starts on a multiple of its element size; the row's bytes, a multiple of 8."""
    layout, at = {}, 0
    for name, (shape, dtype) in sorted(FIELDS.items(), key=lambda f: -f[1][1].itemsize):
        size = math.prod(shape) * dtype.itemsize
        layout[name] = (at, size)
        at += size
    return layout, -(-at // 8) * 8


ROW, ROW_BYTES = _row_layout()
# The same row as a numpy record: the training loop fills its K rows from the laps' numpy
# observations without a torch call per field.
ROW_DTYPE = np.dtype(
    {
        "names": list(FIELDS),
        "formats": [(str(torch.empty((), dtype=d).numpy().dtype), s) for s, d in FIELDS.values()],
        "offsets": [ROW[f][0] for f in FIELDS],
        "itemsize": ROW_BYTES,
    }
)


def field_views(rows: torch.Tensor) -> dict[str, torch.Tensor]:
    """The typed fields of byte rows (..., ROW_BYTES), as views."""
    lead = rows.shape[:-1]
    out = {}
    for name, (shape, dtype) in FIELDS.items():
        at, size = ROW[name]
        out[name] = rows[..., at : at + size].view(dtype).view(*lead, *shape)
    return out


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

    def rows(self) -> torch.Tensor:
        """The K transitions as memory rows (K, ROW_BYTES)."""
        k = self.action.shape[0]
        out = torch.zeros(k, ROW_BYTES, dtype=torch.uint8, device=self.action.device)
        for name, view in field_views(out).items():
            view.copy_(getattr(self, name))
        return out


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
        self.memories = torch.zeros(
            agents, len(self.names), size, ROW_BYTES, dtype=torch.uint8, device=self.device
        )
        self.rows = {name: self.memories[:, m] for m, name in enumerate(self.names)}
        self.data = {name: field_views(rows) for name, rows in self.rows.items()}
        self.count = {name: [0] * agents for name in self.names}
        self.cursor = {name: [0] * agents for name in self.names}
        # where agent k's draw j starts in the flattened memories: its memory's first row
        memory = torch.arange(len(self.names)).repeat_interleave(self.per)
        first = (torch.arange(agents)[:, None] * len(self.names) + memory[None, :]) * size
        self._first_row = first.to(self.device)

    def _memory_of(self, action: int) -> str:
        if len(self.names) == 1:
            return self.names[0]
        return "lane_change" if action != 0 else "keep_lane"

    def add(self, t: Transitions, agents: list[int]) -> None:
        """Store t's row k for each agent k in `agents`."""
        self.add_rows(t.rows(), t.action.tolist(), agents)

    def add_rows(self, rows: torch.Tensor, actions: list[int], agents: list[int]) -> None:
        """Store row k of `rows` (K, ROW_BYTES), whose action is actions[k], for each agent k
        in `agents`."""
        for k in agents:
            name = self._memory_of(actions[k])
            at = self.cursor[name][k]
            self.rows[name][k, at] = rows[k]
            self.cursor[name][k] = (at + 1) % self.size
            self.count[name][k] = min(self.count[name][k] + 1, self.size)

    def ready(self, agents: list[int] | None = None) -> torch.Tensor:
        """(K,) True for the agents (of `agents`; None: all) whose every memory holds its share
        of a batch."""
        return torch.tensor(self.ready_flags(agents), dtype=torch.bool, device=self.device)

    def ready_flags(self, agents: list[int] | None = None) -> list[bool]:
        """`ready` as a list."""
        asked = range(self.agents) if agents is None else set(agents)
        return [
            k in asked and all(self.count[n][k] >= self.per for n in self.names)
            for k in range(self.agents)
        ]

    def sample(self, ready: torch.Tensor, generators: list[torch.Generator]) -> Transitions:
        """A batch (K, batch) per agent: each ready agent draws, with its own generator,
        uniformly with replacement from each memory; the others get row 0 (to be masked).
        The draws are made on CPU (the generators'), then the indices go to the device."""
        index = torch.zeros(self.agents, len(self.names) * self.per, dtype=torch.int64)
        for k in ready.nonzero().flatten().tolist():
            for m, name in enumerate(self.names):
                draw = index[k, m * self.per : (m + 1) * self.per]
                torch.randint(self.count[name][k], (self.per,), generator=generators[k], out=draw)
        index = index.to(self.device) + self._first_row
        flat = self.memories.view(-1, ROW_BYTES)
        batch = torch.index_select(flat, 0, index.flatten()).view(*index.shape, ROW_BYTES)
        return Transitions(**field_views(batch))

    def __len__(self) -> int:
        return sum(sum(c) for c in self.count.values())

    def state_dict(self, agent: int) -> dict:
        """An agent's memories: the filled rows (as plain tensors), count and cursor."""
        out = {}
        for name in self.names:
            n = self.count[name][agent]
            out[name] = {
                "data": {
                    f: column[agent, :n].to("cpu", copy=True, memory_format=torch.contiguous_format)
                    for f, column in self.data[name].items()
                },
                "count": n,
                "cursor": self.cursor[name][agent],
            }
        return out

    def load_state_dict(self, agent: int, state: dict) -> None:
        for name in self.names:
            s = state[name]
            self.rows[name][agent].zero_()
            for field, column in self.data[name].items():
                column[agent, : s["count"]] = s["data"][field]
            self.count[name][agent] = int(s["count"])
            self.cursor[name][agent] = int(s["cursor"])
