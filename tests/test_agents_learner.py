"""The K-agent DQN learner: TorchRL's DQN loss, the target copy, masking, and each agent's
results independent of the others (bitwise)."""

from __future__ import annotations

import io

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import DQNLoss

from lcbench.agents.dqn import DQNLearner
from lcbench.agents.network import make_actor
from lcbench.agents.replay import Transitions
from lcbench.config import AgentConfig

pytestmark = pytest.mark.usefixtures("one_thread")


def stream(k: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)

    def draw() -> Transitions:
        return Transitions(
            grid=torch.rand(k, 45, 3, generator=g) * 2 - 1,
            ego=torch.rand(k, 3, generator=g),
            action=torch.randint(0, 3, (k,), generator=g),
            reward=torch.randn(k, generator=g),
            next_grid=torch.rand(k, 45, 3, generator=g) * 2 - 1,
            next_ego=torch.rand(k, 3, generator=g),
            terminated=torch.rand(k, generator=g) < 0.1,
        )

    return draw


def row(t: Transitions, k: int) -> Transitions:
    return Transitions(**{f: getattr(t, f)[k : k + 1] for f in t.__dataclass_fields__})


@pytest.mark.parametrize("network", ["paper", "keras_as_run"])
def test_the_loss_is_torchrls_dqn_loss_on_the_same_network_and_batch(network):
    learner = DQNLearner(AgentConfig(memory_size=100, network=network), seeds=[3])
    draw = stream(1)
    for _ in range(40):
        learner.store(draw(), [0])
    state = learner.replay_rng[0].get_state()
    batch = learner.memory.sample(learner.memory.ready(), learner.replay_rng)
    stock = DQNLoss(make_actor(learner.online.to_net(0)), delay_value=True)
    stock.make_value_estimator(gamma=0.9)
    td = TensorDict(
        {
            "grid": batch.grid[0],
            "ego": batch.ego[0],
            "action": batch.action[0],
            "next": {
                "grid": batch.next_grid[0],
                "ego": batch.next_ego[0],
                "reward": batch.reward[0].unsqueeze(-1),
                "done": batch.terminated[0].unsqueeze(-1),
                "terminated": batch.terminated[0].unsqueeze(-1),
            },
        },
        [16],
    )
    expected = stock(td)["loss"]
    q = learner.online(batch.grid, batch.ego).gather(-1, batch.action.unsqueeze(-1))
    with torch.no_grad():
        next_q = learner.target(batch.next_grid, batch.next_ego).max(-1).values
    y = batch.reward + 0.9 * (~batch.terminated) * next_q
    torch.testing.assert_close((q.squeeze(-1) - y).square().mean(), expected)
    learner.replay_rng[0].set_state(state)  # the learner's own update draws the same batch
    first = learner.update([0])[0]
    assert first == pytest.approx(float(expected), rel=1e-5)


def test_updates_train_the_acting_network_and_copy_the_target_every_10():
    learner = DQNLearner(AgentConfig(memory_size=100), seeds=[0])
    draw = stream(1)
    for _ in range(40):
        learner.store(draw(), [0])
    start = learner.online.flat.clone()
    for _ in range(9):
        learner.update([0])
    assert not torch.equal(learner.online.flat, start)
    assert torch.equal(learner.target.flat, start)
    learner.update([0])  # the 10th update copies
    assert torch.equal(learner.target.flat, learner.online.flat)
    learner.update([0])
    assert not torch.equal(learner.target.flat, learner.online.flat)
    assert learner.updates == [11]


def test_an_agent_left_out_of_a_step_is_untouched():
    learner = DQNLearner(AgentConfig(memory_size=100), seeds=[0, 1, 2])
    draw = stream(3)
    for _ in range(40):
        learner.store(draw(), [0, 1, 2])
    learner.update([0, 1, 2])
    before = {
        "online": learner.online.flat[1].clone(),
        "m": learner.adam.exp_avg[1].clone(),
        "v": learner.adam.exp_avg_sq[1].clone(),
    }
    losses = learner.update([0, 2])
    assert set(losses) == {0, 2} and learner.updates == [2, 1, 2]
    assert torch.equal(learner.online.flat[1], before["online"])
    assert torch.equal(learner.adam.exp_avg[1], before["m"])
    assert torch.equal(learner.adam.exp_avg_sq[1], before["v"])


@pytest.mark.parametrize("network", ["paper", "keras_as_run"])
def test_an_agent_does_not_depend_on_which_agents_share_its_process(network):
    """Seed 5 alone and seed 5 beside seeds 4 and 6, fed the same transitions while the
    others see other data and sit out different steps: the same losses and weights, bitwise."""
    cfg = AgentConfig(memory_size=200, network=network)
    alone, shared = DQNLearner(cfg, seeds=[5]), DQNLearner(cfg, seeds=[4, 5, 6])
    draw = stream(3, seed=1)
    pattern = ([0, 1, 2], [1], [1, 2], [0, 1])
    for step in range(80):
        t = draw()
        shared.store(t, [0, 1, 2])
        alone.store(row(t, 1), [0])
        a = alone.update([0])
        b = shared.update(pattern[step % 4])
        assert a.get(0) == b.get(1)
        assert torch.equal(alone.online.flat[0], shared.online.flat[1])
        assert torch.equal(alone.target.flat[0], shared.target.flat[1])
    grid, ego = torch.rand(3, 45, 3), torch.rand(3, 3)
    eps = [0.5, 0.5, 0.5]
    assert alone.act(grid[1:2], ego[1:2], eps[:1]) == shared.act(grid, ego, eps)[1:2]


def test_an_agents_checkpoint_continues_identically_in_another_slot():
    original = DQNLearner(AgentConfig(memory_size=200), seeds=[7])
    draw = stream(1, seed=2)
    for _ in range(30):
        original.store(draw(), [0])
        original.update([0])
    buffer = io.BytesIO()
    torch.save(original.state_dict(0), buffer)
    buffer.seek(0)
    moved = DQNLearner(AgentConfig(memory_size=200), seeds=[1, 7])
    moved.load_state_dict(1, torch.load(buffer, weights_only=True))
    for _ in range(20):
        t = draw()
        original.store(t, [0])
        moved.store(
            Transitions(**{f: torch.cat([getattr(t, f)] * 2) for f in t.__dataclass_fields__}), [1]
        )
        assert original.update([0]).get(0) == moved.update([1]).get(1)
    assert torch.equal(original.online.flat[0], moved.online.flat[1])
    # the same actions on the same observations: greedy, and epsilon-greedy (the moved agent
    # has the original's exploration generator too). Inputs spread over [-3, 3], where this
    # network's greedy actions are not all one action (on [-1, 1] they are all 1).
    g = torch.Generator().manual_seed(5)
    grid, ego = torch.rand(40, 45, 3, generator=g) * 6 - 3, torch.rand(40, 3, generator=g) * 6 - 3
    greedy, explored = [], []
    for k in range(40):
        one = (grid[k : k + 1], ego[k : k + 1])
        two = (torch.cat([grid[k : k + 1]] * 2), torch.cat([ego[k : k + 1]] * 2))
        greedy.append(original.act(*one, [0.0])[0])
        assert moved.act(*two, [None, 0.0]) == [None, greedy[-1]]
        explored.append(original.act(*one, [0.5])[0])
        assert moved.act(*two, [None, 0.5]) == [None, explored[-1]]
    assert set(greedy) == {0, 1, 2} and explored != greedy


def test_stacked_adam_is_torchs_adam_for_each_agent():
    """Agents 0 and 2 step five times, agent 1 sits out the first two: each agent's parameters
    follow torch.optim.Adam on its own gradients (torch's update is an addcdiv: equal to
    rounding), and an agent that sits out does not move."""
    from lcbench.agents.optim import StackedAdam

    g = torch.Generator().manual_seed(0)
    start = torch.randn(3, 50, generator=g)
    flat = start.clone()
    adam = StackedAdam(flat, lr=0.01)
    stock = [torch.nn.Parameter(start[k].clone()) for k in range(3)]
    optimizers = [torch.optim.Adam([p], lr=0.01) for p in stock]
    for step in range(5):
        grad = torch.randn(3, 50, generator=g)
        mask = torch.tensor([True, step >= 2, True])
        adam.step(grad, mask)
        for k in range(3):
            if mask[k]:
                stock[k].grad = grad[k].clone()
                optimizers[k].step()
        if step == 1:
            assert torch.equal(flat[1], start[1])
    for k in range(3):
        torch.testing.assert_close(flat[k], stock[k].detach(), rtol=1e-6, atol=1e-7)


def test_a_round_of_16_single_transition_steps_is_the_published_codes_replay():
    """updates_per_decision=16, update_batch=1: one draw of 16, then 16 Adam steps of one
    transition each on the online network, every target from the target network fixed for the
    round (written out here with the module, torch.optim.Adam and plain arithmetic)."""
    cfg = AgentConfig(memory_size=100, updates_per_decision=16, update_batch=1)
    learner = DQNLearner(cfg, seeds=[3])
    draw = stream(1)
    for _ in range(40):
        learner.store(draw(), [0])
    state = learner.replay_rng[0].get_state()
    batch = learner.memory.sample(learner.memory.ready(), learner.replay_rng)
    learner.replay_rng[0].set_state(state)
    net, target = learner.online.to_net(0), learner.target.to_net(0)
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    losses = []
    for i in range(16):
        with torch.no_grad():
            next_q = target(batch.next_grid[0, i : i + 1], batch.next_ego[0, i : i + 1]).max(-1)
        y = batch.reward[0, i] + 0.9 * (~batch.terminated[0, i]) * next_q.values[0]
        q = net(batch.grid[0, i : i + 1], batch.ego[0, i : i + 1])[0, batch.action[0, i]]
        loss = (q - y) ** 2
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss))
    mean_loss = learner.update([0])[0]
    assert mean_loss == pytest.approx(sum(losses) / 16, rel=1e-4)
    for name, value in net.state_dict().items():
        torch.testing.assert_close(
            learner.online.to_net(0).state_dict()[name], value, rtol=1e-4, atol=1e-6
        )
    assert learner.updates == [16] and learner.target_counter == [1]


def act_with_the_forward_always(learner: DQNLearner, grid, ego, eps):
    """`DQNLearner.act` as it was (commit 42ca94d): the forward pass first, every time."""
    greedy = learner.online(grid.unsqueeze(1), ego.unsqueeze(1)).argmax(-1).flatten().tolist()
    actions = []
    for agent, epsilon in enumerate(eps):
        if epsilon is None:
            actions.append(None)
            continue
        g = learner.explore_rng[agent]
        explore = float(torch.rand((), generator=g)) < epsilon
        random_action = int(torch.randint(3, (), generator=g))
        actions.append(random_action if explore else greedy[agent])
    return actions


def test_acting_skips_the_forward_pass_only_when_every_agent_explores(monkeypatch):
    """The same actions and random streams as the forward-first act, at every ε and with an
    agent sitting out; the forward runs exactly when some acting agent acts greedily."""
    k = 3
    now, before = (
        DQNLearner(AgentConfig(), list(range(k))),
        DQNLearner(AgentConfig(), list(range(k))),
    )
    calls = []
    counted = type(now.online).__call__
    monkeypatch.setattr(type(now.online), "__call__", lambda *a: calls.append(1) or counted(*a))
    g = torch.Generator().manual_seed(0)
    skipped = 0
    for i in range(300):
        grid, ego = torch.rand(k, 45, 3, generator=g) * 2 - 1, torch.rand(k, 3, generator=g)
        eps = [(0.0, 0.5, 1.0)[(i + a) % 3] if (i + a) % 5 else None for a in range(k)]
        eps = [1.0, None, 1.0] if i % 7 == 0 else eps  # every acting agent explores
        calls.clear()
        actions = now.act(grid, ego, eps)
        forward_ran = bool(calls)
        assert actions == act_with_the_forward_always(before, grid, ego, eps), i
        acting = [e for e in eps if e is not None]
        if all(e == 1.0 for e in acting):
            assert not forward_ran  # every acting agent explores for sure
        if 0.0 in acting:
            assert forward_ran  # one acts greedily for sure
        skipped += not forward_ran
    assert 300 // 7 <= skipped < 300
    for a in range(k):
        assert torch.equal(now.explore_rng[a].get_state(), before.explore_rng[a].get_state())
