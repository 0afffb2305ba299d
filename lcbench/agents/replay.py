"""Replay memories on TorchRL buffers: the code's two memories (8 + 8) or one uniform buffer.

Checkpointing goes through `state_dict`/`load_state_dict` written here rather than the buffers'
own, which save the whole preallocated storage (20,000 rows from the first transition on): only
the filled part of each storage is saved, as plain tensors that `torch.load(weights_only=True)`
accepts, with the writer's public state; the round trip is tested.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler

from lcbench.compat import storage_tensordict

TRANSITION_KEYS = (
    "grid",
    "ego",
    "action",
    ("next", "grid"),
    ("next", "ego"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
)


def _buffer(size: int, batch: int) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(size), sampler=RandomSampler(), batch_size=batch
    )


class Memory:
    """Lane-change and keep-lane transitions apart (`two=True`) or together.

    A transition whose action asked for a lane change (1 or 2) goes to the lane-change memory.
    Sampling draws half the batch from each memory, so rare lane changes are not drowned out.
    """

    def __init__(self, size: int, batch_size: int, two: bool = True) -> None:
        self.two = two
        self.batch_size = batch_size
        self._batch: TensorDictBase | None = None  # preallocated by the first `sample`
        if two:
            per = batch_size // 2
            self.buffers = {"lane_change": _buffer(size, per), "keep_lane": _buffer(size, per)}
        else:
            self.buffers = {"all": _buffer(size, batch_size)}

    def add(self, transition: TensorDictBase) -> None:
        """Store one transition (batch size [1]) from the collector."""
        td = transition.select(*TRANSITION_KEYS)
        if not self.two:
            name = "all"
        else:
            name = "keep_lane" if int(td["action"].reshape(-1)[0]) == 0 else "lane_change"
        self.buffers[name].extend(td)

    def ready(self) -> bool:
        """True once every memory holds at least its share of a batch."""
        return all(len(b) >= b.batch_size for b in self.buffers.values())

    def sample(self) -> TensorDictBase:
        """A batch, half from each memory: the buffers' own samplers draw the indices.

        The rows are gathered straight from the storages into one preallocated batch, which
        every call overwrites (an update uses its batch before it samples the next one).
        `TensorDictReplayBuffer.sample` plus `torch.cat` index a TensorDict per memory and
        concatenate them, ~0.3 ms of a 5 ms update at batch 16 for the same rows; the indices,
        and so the torch RNG stream, are the same (tested against them).
        """
        if self._batch is None:
            parts = [b.sample() for b in self.buffers.values()]
            batch = torch.cat(parts, 0) if len(parts) > 1 else parts[0]
            self._batch = batch.select(*TRANSITION_KEYS).clone()
            self._columns = [(k, self._batch.get(k)) for k in TRANSITION_KEYS]
            return self._batch
        start = 0
        for buf in self.buffers.values():
            index, _ = buf.sampler.sample(buf.storage, buf.batch_size)
            stored = storage_tensordict(buf)
            stop = start + len(index)
            for key, column in self._columns:
                torch.index_select(stored.get(key), 0, index, out=column[start:stop])
            start = stop
        return self._batch

    def __len__(self) -> int:
        return sum(len(b) for b in self.buffers.values())

    def state_dict(self) -> dict:
        out = {}
        for name, buf in self.buffers.items():
            n = len(buf)
            data = buf.storage[:n].select(*TRANSITION_KEYS) if n else None
            flat = {} if data is None else {k: v.clone() for k, v in data.flatten_keys(".").items()}
            writer = buf.writer.state_dict()
            out[name] = {"data": flat, "cursor": writer["_cursor"], "write_count": buf.write_count}
        return out

    def load_state_dict(self, state: dict) -> None:
        for name, buf in self.buffers.items():
            s = state[name]
            if s["data"]:
                data = TensorDict(s["data"]).unflatten_keys(".")
                data.batch_size = data["action"].shape[:1]
                buf.extend(data)
            buf.writer.load_state_dict({"_cursor": s["cursor"], "_write_count": s["write_count"]})
