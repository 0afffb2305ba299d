"""The replay memories of K agents: routing, 8 + 8 batches, rings, checkpoints, own streams."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from lcbench.agents.replay import FIELDS, ROW_DTYPE, StackedMemory, Transitions


def transitions(values, actions) -> Transitions:
    """One transition per agent, its grid filled with `values[k]`, action `actions[k]`."""
    k = len(values)
    value = torch.tensor(values, dtype=torch.float32)
    return Transitions(
        grid=value.view(k, 1, 1).expand(k, 45, 3).clone(),
        ego=torch.rand(k, 3),
        action=torch.tensor(actions),
        reward=value.clone(),
        next_grid=torch.rand(k, 45, 3),
        next_ego=torch.rand(k, 3),
        terminated=torch.zeros(k, dtype=torch.bool),
    )


def gens(k: int, seed: int = 0) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(seed + i) for i in range(k)]


def test_two_memories_give_8_plus_8():
    memory = StackedMemory(agents=1, size=20_000, batch_size=16, two=True)
    for i in range(100):
        memory.add(transitions([i], [0]), [0])
        assert not memory.ready()[0]  # no lane-change transitions yet
    for i in range(7):
        memory.add(transitions([100 + i], [1 + i % 2]), [0])
    assert not memory.ready()[0]
    memory.add(transitions([107], [2]), [0])
    assert memory.ready()[0]
    batch = memory.sample(memory.ready(), gens(1))
    assert batch.action.shape == (1, 16)
    assert (batch.action[0, :8] != 0).all() and (batch.action[0, 8:] == 0).all()
    assert (batch.reward[0, :8] >= 100).all() and (batch.reward[0, 8:] < 100).all()


def test_one_uniform_memory_option():
    memory = StackedMemory(agents=1, size=50, batch_size=16, two=False)
    for i in range(20):
        memory.add(transitions([i], [i % 3]), [0])
    assert memory.ready()[0]
    assert memory.sample(memory.ready(), gens(1)).action.shape == (1, 16)


def test_only_the_given_agents_store_and_each_keeps_its_own():
    memory = StackedMemory(agents=3, size=10, batch_size=4, two=True)
    for i in range(6):
        memory.add(transitions([i, 10 + i, 20 + i], [i % 2, 1, 0]), [0, 2])
    assert memory.count["keep_lane"] == [3, 0, 6]
    assert memory.count["lane_change"] == [3, 0, 0]
    assert torch.equal(memory.data["keep_lane"]["reward"][2, :6], torch.arange(20.0, 26.0))
    assert memory.ready().tolist() == [True, False, False]


def test_the_ring_overwrites_its_oldest_row():
    memory = StackedMemory(agents=1, size=5, batch_size=2, two=False)
    for i in range(7):
        memory.add(transitions([i], [0]), [0])
    assert memory.data["all"]["reward"][0].tolist() == [5.0, 6.0, 2.0, 3.0, 4.0]
    assert memory.cursor["all"] == [2] and memory.count["all"] == [5]


def test_an_agents_samples_do_not_depend_on_the_other_agents():
    alone = StackedMemory(agents=1, size=50, batch_size=16, two=True)
    shared = StackedMemory(agents=3, size=50, batch_size=16, two=True)
    for i in range(60):
        alone.add(transitions([i], [i % 3]), [0])
        shared.add(transitions([-i, i, 2 * i], [0, i % 3, (i + 1) % 3]), [0, 1, 2])
    a = alone.sample(alone.ready(), gens(1, seed=7))
    ready = torch.tensor([False, True, True])  # agent 0 sits out this time
    b = shared.sample(ready, [torch.Generator(), torch.Generator().manual_seed(7), gens(1)[0]])
    assert torch.equal(a.grid[0], b.grid[1]) and torch.equal(a.reward[0], b.reward[1])


def test_an_agents_memory_round_trips_through_a_weights_only_checkpoint():
    memory = StackedMemory(agents=2, size=5, batch_size=4)
    for i in range(13):
        memory.add(transitions([i, 100 + i], [i % 3, 0]), [0, 1])
    buffer = io.BytesIO()
    torch.save(memory.state_dict(1), buffer)
    buffer.seek(0)
    restored = StackedMemory(agents=3, size=5, batch_size=4)
    restored.load_state_dict(2, torch.load(buffer, weights_only=True))
    for name in memory.names:
        for field, column in memory.data[name].items():
            assert torch.equal(column[1], restored.data[name][field][2]), (name, field)
        assert memory.count[name][1] == restored.count[name][2]
        assert memory.cursor[name][1] == restored.cursor[name][2]


class FieldByFieldMemory:
    """The memories as they were before their rows were packed (commit 42ca94d): one tensor per
    field and memory, one index operation per field; the reference of the test below."""

    def __init__(self, agents: int, size: int, batch_size: int, two: bool = True) -> None:
        self.agents, self.size = agents, size
        self.names = ("lane_change", "keep_lane") if two else ("all",)
        self.per = batch_size // len(self.names)
        self.data = {
            name: {
                f: torch.zeros(agents, size, *shape, dtype=dtype)
                for f, (shape, dtype) in FIELDS.items()
            }
            for name in self.names
        }
        self.count = {name: torch.zeros(agents, dtype=torch.int64) for name in self.names}
        self.cursor = {name: torch.zeros(agents, dtype=torch.int64) for name in self.names}

    def add(self, t: Transitions, agents: torch.Tensor) -> None:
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

    def sample(self, ready: torch.Tensor, generators: list[torch.Generator]) -> Transitions:
        parts = []
        agent = torch.arange(self.agents).unsqueeze(1)
        for name in self.names:
            index = torch.zeros(self.agents, self.per, dtype=torch.int64)
            counts = self.count[name].tolist()
            for k in ready.nonzero().flatten().tolist():
                index[k] = torch.randint(counts[k], (self.per,), generator=generators[k])
            parts.append({f: column[agent, index] for f, column in self.data[name].items()})
        return Transitions(**{f: torch.cat([p[f] for p in parts], dim=1) for f in FIELDS})


def random_transitions(k: int, g: torch.Generator) -> Transitions:
    return Transitions(
        grid=torch.randn(k, 45, 3, generator=g),
        ego=torch.randn(k, 3, generator=g),
        action=torch.randint(3, (k,), generator=g),
        reward=torch.randn(k, generator=g),
        next_grid=torch.randn(k, 45, 3, generator=g),
        next_ego=torch.randn(k, 3, generator=g),
        terminated=torch.rand(k, generator=g) < 0.2,
    )


@pytest.mark.parametrize("two", [True, False])
def test_packed_rows_store_and_draw_what_the_field_by_field_memories_did(two):
    """Same transitions stored (agents sitting out, rings wrapping), same draws: every field of
    every batch equal bit for bit, with its dtype and shape; and the packed memory's checkpoint
    is the field-by-field one (so checkpoints from before load)."""
    k, size, batch = 3, 7, 4
    packed, reference = StackedMemory(k, size, batch, two), FieldByFieldMemory(k, size, batch, two)
    g = torch.Generator().manual_seed(3)
    streams = {m: gens(k, seed=11) for m in ("packed", "reference")}
    drawn = 0
    for step in range(40):
        t = random_transitions(k, g)
        agents = [a for a in range(k) if (step + a) % 4]  # each agent sits out now and then
        packed.add(t, agents)
        reference.add(t, torch.tensor(agents))
        ready = packed.ready()
        if not ready.any():
            continue
        ready[step % k] = False  # one ready agent skips this draw
        a = packed.sample(ready, streams["packed"])
        b = reference.sample(ready, streams["reference"])
        for f in FIELDS:
            x, y = getattr(a, f), getattr(b, f)
            assert x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y), (step, f)
        drawn += 1
    assert drawn > 20
    for name in packed.names:
        assert packed.count[name] == reference.count[name].tolist()
        assert packed.cursor[name] == reference.cursor[name].tolist()
    for agent in range(k):
        state = packed.state_dict(agent)
        for name in packed.names:
            n = int(reference.count[name][agent])
            assert state[name]["count"] == n
            for f, column in reference.data[name].items():
                assert torch.equal(state[name]["data"][f], column[agent, :n]), (name, f)


def test_numpy_records_are_the_memory_rows():
    """The training loop's numpy records (ROW_DTYPE) hold each field where the memory's byte
    rows do: a transition stored either way is the same bytes."""
    t = random_transitions(3, torch.Generator().manual_seed(5))
    records = np.zeros(3, ROW_DTYPE)
    for f in FIELDS:
        records[f] = getattr(t, f).numpy()
    assert np.array_equal(records.view(np.uint8).reshape(3, -1), t.rows().numpy())
