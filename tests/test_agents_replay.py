"""The replay memories of K agents: routing, 8 + 8 batches, rings, checkpoints, own streams."""

from __future__ import annotations

import io

import torch

from lcbench.agents.replay import StackedMemory, Transitions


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
        memory.add(transitions([i], [0]), torch.tensor([0]))
        assert not memory.ready()[0]  # no lane-change transitions yet
    for i in range(7):
        memory.add(transitions([100 + i], [1 + i % 2]), torch.tensor([0]))
    assert not memory.ready()[0]
    memory.add(transitions([107], [2]), torch.tensor([0]))
    assert memory.ready()[0]
    batch = memory.sample(memory.ready(), gens(1))
    assert batch.action.shape == (1, 16)
    assert (batch.action[0, :8] != 0).all() and (batch.action[0, 8:] == 0).all()
    assert (batch.reward[0, :8] >= 100).all() and (batch.reward[0, 8:] < 100).all()


def test_one_uniform_memory_option():
    memory = StackedMemory(agents=1, size=50, batch_size=16, two=False)
    for i in range(20):
        memory.add(transitions([i], [i % 3]), torch.tensor([0]))
    assert memory.ready()[0]
    assert memory.sample(memory.ready(), gens(1)).action.shape == (1, 16)


def test_only_the_given_agents_store_and_each_keeps_its_own():
    memory = StackedMemory(agents=3, size=10, batch_size=4, two=True)
    for i in range(6):
        memory.add(transitions([i, 10 + i, 20 + i], [i % 2, 1, 0]), torch.tensor([0, 2]))
    assert memory.count["keep_lane"].tolist() == [3, 0, 6]
    assert memory.count["lane_change"].tolist() == [3, 0, 0]
    assert torch.equal(memory.data["keep_lane"]["reward"][2, :6], torch.arange(20.0, 26.0))
    assert memory.ready().tolist() == [True, False, False]


def test_the_ring_overwrites_its_oldest_row():
    memory = StackedMemory(agents=1, size=5, batch_size=2, two=False)
    for i in range(7):
        memory.add(transitions([i], [0]), torch.tensor([0]))
    assert memory.data["all"]["reward"][0].tolist() == [5.0, 6.0, 2.0, 3.0, 4.0]
    assert memory.cursor["all"].tolist() == [2] and memory.count["all"].tolist() == [5]


def test_an_agents_samples_do_not_depend_on_the_other_agents():
    alone = StackedMemory(agents=1, size=50, batch_size=16, two=True)
    shared = StackedMemory(agents=3, size=50, batch_size=16, two=True)
    for i in range(60):
        alone.add(transitions([i], [i % 3]), torch.tensor([0]))
        shared.add(transitions([-i, i, 2 * i], [0, i % 3, (i + 1) % 3]), torch.tensor([0, 1, 2]))
    a = alone.sample(alone.ready(), gens(1, seed=7))
    ready = torch.tensor([False, True, True])  # agent 0 sits out this time
    b = shared.sample(ready, [torch.Generator(), torch.Generator().manual_seed(7), gens(1)[0]])
    assert torch.equal(a.grid[0], b.grid[1]) and torch.equal(a.reward[0], b.reward[1])


def test_an_agents_memory_round_trips_through_a_weights_only_checkpoint():
    memory = StackedMemory(agents=2, size=5, batch_size=4)
    for i in range(13):
        memory.add(transitions([i, 100 + i], [i % 3, 0]), torch.tensor([0, 1]))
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
