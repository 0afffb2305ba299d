"""The DQN update against hand arithmetic: target r + gamma * max_a' Q_target(s', a') (0 for a
terminal s'), squared TD error averaged over the batch, one Adam step on it.

The networks are made constant (every weight zero, only the last layer's bias set), so each
Q-value is a known number whatever the observation.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from lcbench.agents.dqn import DQNAgent
from lcbench.config import AgentConfig

GAMMA = 0.9
ONLINE_Q = torch.tensor([0.5, -0.2, 0.1])  # Q(s, .) for every s
TARGET_Q = torch.tensor([1.0, 3.0, 2.0])  # Q_target(s', .) for every s'


def constant(net: torch.nn.Module, last_bias: torch.Tensor) -> None:
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        net.head[-1].bias.copy_(last_bias)


def batch(actions, rewards, terminated) -> TensorDict:
    n = len(actions)
    return TensorDict(
        {
            "grid": torch.rand(n, 45, 3),
            "ego": torch.rand(n, 3),
            "action": torch.tensor(actions),
            "next": {
                "grid": torch.rand(n, 45, 3),
                "ego": torch.rand(n, 3),
                "reward": torch.tensor(rewards).reshape(n, 1),
                "done": torch.tensor(terminated).reshape(n, 1),
                "terminated": torch.tensor(terminated).reshape(n, 1),
            },
        },
        [n],
    )


def agent(**overrides) -> DQNAgent:
    cfg = AgentConfig(gamma=GAMMA, **overrides)
    torch.manual_seed(0)
    a = DQNAgent(cfg)
    net = a.actor.module[0].module
    constant(net, ONLINE_Q)
    target = a.loss.target_value_network_params
    for key, value in target.flatten_keys(".").items():
        value.data.zero_()
        if key.endswith("head.4.bias"):
            value.data.copy_(TARGET_Q)
    return a


def test_td_target_and_loss_on_a_two_transition_batch():
    a = agent()
    td = batch(actions=[0, 2], rewards=[1.0, -0.5], terminated=[False, True])
    loss = a.loss(td)["loss"].item()
    y = [1.0 + GAMMA * 3.0, -0.5]  # the terminal transition has no bootstrap
    q = [0.5, 0.1]  # Q(s, a) of the actions taken
    expected = ((q[0] - y[0]) ** 2 + (q[1] - y[1]) ** 2) / 2
    assert loss == pytest.approx(expected, rel=1e-6)  # (0.5 - 3.7)^2 / 2 + (0.6)^2 / 2 = 5.3


def test_the_optimiser_steps_down_the_td_error():
    lr = 1e-3
    a = agent(lr=lr, batch_size=2, two_memories=False, memory_size=4)
    td = batch(actions=[2, 2], rewards=[1.0, 1.0], terminated=[False, False])
    for i in range(2):
        a.memory.add(td[i : i + 1])
    net = a.actor.module[0].module
    before = net.head[-1].bias.detach().clone()
    loss = a.update()
    y = 1.0 + GAMMA * 3.0  # both rows alike: 3.7
    assert loss == pytest.approx((0.1 - y) ** 2, rel=1e-6)
    after = net.head[-1].bias.detach()
    # d loss / d bias[2] = 2 (0.1 - 3.7) < 0; Adam's first step moves it by lr against the sign.
    assert after[2] - before[2] == pytest.approx(lr, rel=1e-4)
    assert torch.equal(after[:2], before[:2])  # actions not taken get no gradient


def test_the_target_network_is_not_trained():
    a = agent(batch_size=2, two_memories=False, memory_size=4)
    td = batch(actions=[1, 1], rewards=[0.0, 0.0], terminated=[False, False])
    for i in range(2):
        a.memory.add(td[i : i + 1])
    a.update()
    target = a.loss.target_value_network_params.flatten_keys(".")
    bias = next(v for k, v in target.items() if k.endswith("head.4.bias"))
    assert torch.equal(bias, TARGET_Q)
