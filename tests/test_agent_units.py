"""Fast unit tests of the agent's parts: network shapes, epsilon schedules, replay memories."""

from __future__ import annotations

import io
import math

import pytest
import torch
from tensordict import TensorDict

from lcbench.agents.envs import episode_seed
from lcbench.agents.epsilon import epsilon_report, epsilon_staged, make_schedule
from lcbench.agents.network import LaneChangeQNet, make_actor
from lcbench.agents.replay import TRANSITION_KEYS, Memory
from lcbench.config import AgentConfig, EpsilonConfig


def test_network_has_the_paper_layer_shapes():
    net = LaneChangeQNet()
    convs = [m for m in net.conv if isinstance(m, torch.nn.Conv2d)]
    assert [tuple(c.weight.shape) for c in convs] == [(64, 1, 4, 2), (64, 64, 4, 2), (3, 64, 1, 1)]
    assert all(c.stride == (1, 1) and c.padding == (0, 0) for c in convs)
    dense = [m for m in net.head if isinstance(m, torch.nn.Linear)]
    assert [(d.in_features, d.out_features) for d in dense] == [(117 + 3, 256), (256, 64), (64, 3)]
    x = torch.zeros(5, 1, 45, 3)
    shapes = []
    for layer in net.conv:
        x = layer(x)
        shapes.append(tuple(x.shape[1:]))
    assert shapes[0] == (64, 42, 2) and shapes[2] == (64, 39, 1) and shapes[4] == (3, 39, 1)
    assert shapes[-1] == (117,)
    assert net(torch.zeros(5, 45, 3), torch.zeros(5, 3)).shape == (5, 3)


def test_actor_is_greedy_over_q_values():
    actor = make_actor()
    td = actor(TensorDict(grid=torch.rand(4, 45, 3), ego=torch.rand(4, 3), batch_size=[4]))
    assert torch.equal(td["action"], td["action_value"].argmax(-1))
    assert td["action"].dtype == torch.int64


def test_report_epsilon_schedule():
    assert epsilon_report(0) == 1.0
    assert epsilon_report(1) == pytest.approx(0.99985)
    assert epsilon_report(1000) == pytest.approx(0.99985**1000)  # ~0.861
    assert epsilon_report(10_000) == pytest.approx(0.2231, abs=1e-4)
    floor_at = math.ceil(math.log(0.03) / math.log(0.99985))  # ~23,376 updates
    assert epsilon_report(floor_at - 1) > 0.03
    assert epsilon_report(floor_at) == 0.03
    assert epsilon_report(33_000) == 0.03


def test_staged_epsilon_schedule_uses_the_codes_floors():
    assert epsilon_staged(20_000, episode=10) == 0.3  # 0.99985**20000 = 0.0498 < 0.3
    assert epsilon_staged(20_000, episode=39) == 0.3
    assert epsilon_staged(20_000, episode=40) == 0.1
    assert epsilon_staged(20_000, episode=70) == pytest.approx(0.99985**20_000)
    assert epsilon_staged(30_000, episode=70) == 0.03
    assert epsilon_staged(100, episode=0) == pytest.approx(0.99985**100)
    cfg = EpsilonConfig(schedule="staged", staged_floors=[[40.0, 0.3], [70.0, 0.1]])
    assert make_schedule(cfg)(20_000, 50) == 0.1
    cfg.schedule = "report"
    assert make_schedule(cfg)(20_000, 50) == pytest.approx(0.0498, 1e-2)


def _transition(i: int, action: int) -> TensorDict:
    return TensorDict(
        {
            "grid": torch.full((1, 45, 3), float(i)),
            "ego": torch.rand(1, 3),
            "action": torch.tensor([action]),
            "episode_stats": torch.zeros(1, 7, dtype=torch.float64),  # not stored
            "next": {
                "grid": torch.rand(1, 45, 3),
                "ego": torch.rand(1, 3),
                "reward": torch.rand(1, 1),
                "done": torch.zeros(1, 1, dtype=torch.bool),
                "terminated": torch.zeros(1, 1, dtype=torch.bool),
            },
        },
        [1],
    )


def test_two_memories_give_8_plus_8():
    memory = Memory(size=20_000, batch_size=16, two=True)
    for i in range(100):
        memory.add(_transition(i, action=0))
        assert not memory.ready()  # no lane-change transitions yet
    for i in range(7):
        memory.add(_transition(100 + i, action=1 + i % 2))
    assert not memory.ready()
    memory.add(_transition(107, action=2))
    assert memory.ready()
    batch = memory.sample()
    assert batch.batch_size == torch.Size([16])
    assert int((batch["action"] == 0).sum()) == 8
    assert int((batch["action"] != 0).sum()) == 8
    assert "episode_stats" not in batch.keys()


def test_one_uniform_buffer_option():
    memory = Memory(size=50, batch_size=16, two=False)
    for i in range(20):
        memory.add(_transition(i, action=0))
    assert memory.ready() and memory.sample().batch_size == torch.Size([16])


def test_memory_checkpoint_round_trip_after_wrapping():
    """Saved with torch.save, loaded with weights_only=True: same contents, cursor, samples."""
    memory = Memory(size=5, batch_size=4)
    for i in range(13):
        memory.add(_transition(i, action=i % 3))
    buffer = io.BytesIO()
    torch.save(memory.state_dict(), buffer)
    buffer.seek(0)
    restored = Memory(size=5, batch_size=4)
    restored.load_state_dict(torch.load(buffer, weights_only=True))
    for name in memory.buffers:
        a, b = memory.buffers[name], restored.buffers[name]
        assert len(a) == len(b)
        assert torch.equal(a.storage[: len(a)]["grid"], b.storage[: len(b)]["grid"])
    torch.manual_seed(3)
    first = memory.sample()
    torch.manual_seed(3)
    second = restored.sample()
    assert torch.equal(first["grid"], second["grid"])
    assert torch.equal(first["next", "reward"], second["next", "reward"])
    for i in range(4):  # the ring buffers go on writing at the same place
        memory.add(_transition(100 + i, action=1))
        restored.add(_transition(100 + i, action=1))
    for name in memory.buffers:
        assert torch.equal(
            memory.buffers[name].storage[:]["grid"], restored.buffers[name].storage[:]["grid"]
        )


def test_episode_seeds_are_distinct_and_disjoint_between_stages():
    train = {episode_seed(s, "train", e) for s in range(5) for e in range(200)}
    test = {episode_seed(s, "test", e) for s in range(5) for e in range(200)}
    assert len(train) == 1000 and len(test) == 1000
    assert not train & test


def test_unfolded_convolutions_equal_torch_convolutions():
    net = LaneChangeQNet()
    grid = torch.rand(16, 45, 3) * 2 - 1
    torch.testing.assert_close(net._convolutions(grid), net.conv(grid[:, None]))
    torch.testing.assert_close(net._convolutions(grid[:1]), net.conv(grid[:1, None]))


def test_updates_train_the_acting_network_and_copy_the_target_every_10():
    from lcbench.agents.dqn import DQNAgent

    agent = DQNAgent(AgentConfig())
    for i in range(40):
        agent.memory.add(_transition(i, action=i % 3))
    online = agent.actor.module[0].module.head[4].weight
    target_key = "target_value_network_params.module.0.module.head.4.weight"
    start = online.detach().clone()
    for _ in range(9):
        agent.update()
    assert not torch.equal(online, start)  # the collector's policy is the trained network
    assert torch.equal(agent.loss.state_dict()[target_key], start)
    agent.update()  # the 10th update copies
    assert torch.equal(agent.loss.state_dict()[target_key], online.detach())
    agent.update()
    assert not torch.equal(agent.loss.state_dict()[target_key], online.detach())


def _grads_of(loss_module, loss) -> list[torch.Tensor]:
    params = list(loss_module.parameters())
    return list(torch.autograd.grad(loss, params))


def test_lean_loss_is_bitwise_torchrls_dqn_loss_also_after_updates_and_a_reload():
    from torchrl.objectives import DQNLoss

    from lcbench.agents.dqn import DQNAgent

    agent_cfg = AgentConfig()
    agent = DQNAgent(agent_cfg)
    for i in range(40):
        transition = _transition(i, action=i % 3)
        transition["next", "terminated"][:] = i % 7 == 0  # some transitions end the bootstrap
        transition["next", "grid"].mul_(2).sub_(1)
        agent.memory.add(transition)

    def check(a: DQNAgent) -> None:
        batch = a.memory.sample()
        lean = a.loss(batch.clone())["loss"]
        stock = DQNLoss.forward(a.loss, batch.clone())["loss"]
        assert torch.equal(lean, stock)
        for g_lean, g_stock in zip(_grads_of(a.loss, lean), _grads_of(a.loss, stock), strict=True):
            assert torch.equal(g_lean, g_stock)

    check(agent)
    for _ in range(15):  # past a hard target copy, so online and target differ and are copied
        agent.update()
    check(agent)
    buffer = io.BytesIO()
    torch.save(agent.state_dict(), buffer)
    buffer.seek(0)
    reloaded = DQNAgent(agent_cfg)
    reloaded.load_state_dict(torch.load(buffer, weights_only=True))
    check(reloaded)
    assert len(list(reloaded.loss.parameters())) == 12  # the target copy is not trained
    stock = DQNLoss(make_actor(), delay_value=True, action_space="categorical")
    stock.make_value_estimator(gamma=agent_cfg.gamma)
    assert list(reloaded.loss.state_dict()) == list(stock.state_dict())  # checkpoints unchanged


def test_row_windows_backward_is_bitwise_autograds_unfold_backward():
    from lcbench.agents.network import _RowWindows

    h = torch.randn(16, 42, 2, 64, requires_grad=True)
    grad = torch.randn(16, 39, 512)
    plain = h.unfold(1, 4, 1).permute(0, 1, 3, 4, 2).reshape(16, 39, 512)
    windows = _RowWindows.apply(h)
    assert torch.equal(windows, plain)
    (expected,) = torch.autograd.grad(plain, h, grad)
    (got,) = torch.autograd.grad(windows, h, grad)
    assert torch.equal(got, expected)


@pytest.mark.parametrize("two", [True, False])
def test_sampling_gives_the_rows_and_rng_stream_of_torchrls_buffer_sample(two):
    memory = Memory(size=50, batch_size=16, two=two)
    for i in range(70):  # past the storage's end: the writers wrap
        memory.add(_transition(i, action=i % 3))

    def stock() -> TensorDict:
        parts = [b.sample() for b in memory.buffers.values()]
        return torch.cat(parts, 0).select(*TRANSITION_KEYS)

    for _ in range(5):
        state = torch.get_rng_state()
        expected = stock()
        after_stock = torch.get_rng_state()
        torch.set_rng_state(state)
        got = memory.sample()
        assert torch.equal(torch.get_rng_state(), after_stock)
        assert (got == expected).all()
