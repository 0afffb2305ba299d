"""The DQN update against hand arithmetic: target r + gamma * max_a' Q_target(s', a') (0 for a
terminal s'), squared TD error averaged over the batch, one Adam step on it.

The networks are made constant (every weight zero, only the last layer's bias set), so each
Q-value is a known number whatever the observation.
"""

from __future__ import annotations

import pytest
import torch

from lcbench.agents.dqn import DQNLearner
from lcbench.agents.replay import Transitions
from lcbench.config import AgentConfig

GAMMA = 0.9
ONLINE_Q = torch.tensor([0.5, -0.2, 0.1])  # Q(s, .) for every s
TARGET_Q = torch.tensor([1.0, 3.0, 2.0])  # Q_target(s', .) for every s'


def constant(net, last_bias: torch.Tensor) -> None:
    with torch.no_grad():
        for p in net.params.values():
            p.zero_()
        net.params["head.4.bias"][0] = last_bias


def learner(**overrides) -> DQNLearner:
    agent = DQNLearner(AgentConfig(gamma=GAMMA, **overrides), seeds=[0])
    constant(agent.online, ONLINE_Q)
    constant(agent.target, TARGET_Q)
    return agent


def transitions(actions, rewards, terminated) -> Transitions:
    n = len(actions)
    return Transitions(
        grid=torch.rand(n, 45, 3),
        ego=torch.rand(n, 3),
        action=torch.tensor(actions),
        reward=torch.tensor(rewards),
        next_grid=torch.rand(n, 45, 3),
        next_ego=torch.rand(n, 3),
        terminated=torch.tensor(terminated),
    )


def store(agent: DQNLearner, t: Transitions) -> None:
    for i in range(len(t.action)):
        agent.store(
            Transitions(**{f: getattr(t, f)[i : i + 1] for f in t.__dataclass_fields__}), [0]
        )


def test_td_target_and_loss_on_a_two_transition_batch():
    agent = learner(batch_size=2, two_memories=False, memory_size=2)
    store(agent, transitions(actions=[0, 2], rewards=[1.0, -0.5], terminated=[False, True]))
    # a batch of 2 drawn with replacement from these 2: the loss is the mean over what it drew
    state = agent.replay_rng[0].get_state()
    drawn = torch.randint(2, (2,), generator=agent.replay_rng[0]).tolist()
    agent.replay_rng[0].set_state(state)
    y = [1.0 + GAMMA * 3.0, -0.5]  # the terminal transition has no bootstrap
    q = [0.5, 0.1]  # Q(s, a) of the actions taken
    expected = sum((q[i] - y[i]) ** 2 for i in drawn) / 2  # (0.5 - 3.7)^2 or (0.6)^2 each
    assert agent.update([0])[0] == pytest.approx(expected, rel=1e-6)


def test_the_optimiser_steps_down_the_td_error():
    lr = 1e-3
    agent = learner(lr=lr, batch_size=2, two_memories=False, memory_size=4)
    store(agent, transitions(actions=[2, 2], rewards=[1.0, 1.0], terminated=[False, False]))
    before = agent.online.params["head.4.bias"][0].detach().clone()
    loss = agent.update([0])[0]
    y = 1.0 + GAMMA * 3.0  # both rows alike: 3.7
    assert loss == pytest.approx((0.1 - y) ** 2, rel=1e-6)
    after = agent.online.params["head.4.bias"][0].detach()
    # d loss / d bias[2] = 2 (0.1 - 3.7) < 0; Adam's first step moves it by lr against the sign.
    assert after[2] - before[2] == pytest.approx(lr, rel=1e-4)
    assert torch.equal(after[:2], before[:2])  # actions not taken get no gradient


def test_the_target_network_is_not_trained():
    agent = learner(batch_size=2, two_memories=False, memory_size=4)
    store(agent, transitions(actions=[1, 1], rewards=[0.0, 0.0], terminated=[False, False]))
    agent.update([0])
    assert torch.equal(agent.target.params["head.4.bias"][0], TARGET_Q)
