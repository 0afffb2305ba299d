"""The learner's cheaper update paths compute what the plain ones computed, bit for bit.

The published code's learner (agent=original_code: the Keras network, 16 steps of one
transition per decision) spends its time streaming its 1.94M parameters, their gradients and
Adam's moments; its update was made cheaper without changing a bit of what it computes (the
reference runs are keyed by lcbench.semantics.LEARNER, which did not move). Each shortcut is
checked here against the code as it was (commit 24d3604), kept below as the reference: Adam's
sqrt of a raised second moment, Adam piece by piece, and whole learners of both networks with
both update shapes: losses, actions, weights, target weights, Adam's moments and step counts.
"""

from __future__ import annotations

import pytest
import torch

import lcbench.agents.network as network
from lcbench.agents.dqn import DQNLearner
from lcbench.agents.optim import PIECE, PIECES_FROM, SQRT_FLOOR, StackedAdam, _floor_is_exact
from lcbench.agents.replay import Transitions
from lcbench.config import AgentConfig


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # a run's thread count (threads=1)
    yield
    torch.set_num_threads(before)


# ---------------------------------------------------------------- the code before, as reference
def reference_linear(x, weight, bias):
    return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))


def reference_flat_grad(self, grads):
    return torch.cat([g.reshape(self.agents, -1) for g in grads], dim=1)


@torch.no_grad()
def reference_adam_step(self, grad, mask):
    """StackedAdam.step as it was."""
    if bool(mask.all()):
        rows = slice(None)
    elif bool(mask.any()):
        rows = mask.nonzero().flatten()
    else:
        return
    everyone = isinstance(rows, slice)
    g = grad[rows]
    self.steps[rows] += 1
    steps = self.steps[rows]
    m = self.exp_avg[rows].lerp_(g, 1 - self.beta1)
    v = self.exp_avg_sq[rows].mul_(self.beta2).addcmul_(g, g, value=1 - self.beta2)
    step_size = (self.lr / (1 - self.beta1**steps)).to(g.dtype)
    correction2_sqrt = (1 - self.beta2**steps).sqrt().to(g.dtype)
    denom = v.sqrt().div_(correction2_sqrt).add_(self.eps)
    update = torch.div(m, denom).mul_(step_size)
    if everyone:
        self.params.sub_(update)
        return
    self.params[rows] = self.params[rows] - update
    self.exp_avg[rows] = m
    self.exp_avg_sq[rows] = v


@pytest.fixture
def reference(monkeypatch):
    """Switch the learner to the code as it was."""

    def use():
        monkeypatch.setattr(network, "_linear", reference_linear)
        monkeypatch.setattr(network.StackedQNet, "flat_grad", reference_flat_grad)
        monkeypatch.setattr(StackedAdam, "step", reference_adam_step)

    return use


def bits(t: torch.Tensor) -> torch.Tensor:
    return t.detach().contiguous().view(torch.int32 if t.dtype == torch.float32 else torch.int64)


def assert_bitwise(a: torch.Tensor, b: torch.Tensor) -> None:
    assert a.shape == b.shape and a.dtype == b.dtype
    assert torch.equal(bits(a), bits(b)), f"{int((bits(a) != bits(b)).sum())} elements differ"


# ----------------------------------------------------------------------------- whole learners
def stream(k: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    blank = torch.rand(k, 45, 3, generator=g) < 0.7  # most cells empty, as on the road

    def draw() -> Transitions:
        return Transitions(
            grid=torch.where(blank, 1.0, torch.rand(k, 45, 3, generator=g) * 2 - 1),
            ego=torch.rand(k, 3, generator=g),
            action=torch.randint(0, 3, (k,), generator=g),
            reward=torch.randn(k, generator=g),
            next_grid=torch.where(blank, 1.0, torch.rand(k, 45, 3, generator=g) * 2 - 1),
            next_ego=torch.rand(k, 3, generator=g),
            terminated=torch.rand(k, generator=g) < 0.1,
        )

    return draw


def run_learner(cfg: AgentConfig, k: int, rounds: int) -> dict:
    learner = DQNLearner(cfg, seeds=list(range(10, 10 + k)))
    draw = stream(k, seed=4)
    for _ in range(40):
        learner.store(draw(), list(range(k)))
    losses = []
    for i in range(rounds):
        learner.store(draw(), list(range(k)))
        agents = list(range(k)) if k == 1 or i % 3 else list(range(1, k))  # some masked
        losses.append(learner.update(agents, [i // 4] * k))
    return {
        "losses": losses,
        "online": learner.online.flat.clone(),
        "target": learner.target.flat.clone(),
        "exp_avg": learner.adam.exp_avg.clone(),
        "exp_avg_sq": learner.adam.exp_avg_sq.clone(),
        "steps": learner.adam.steps.clone(),
        "act": learner.act(*(torch.rand(k, 45, 3), torch.rand(k, 3)), [0.0] * k),
    }


@pytest.mark.parametrize(
    ("network_name", "steps", "k", "rounds"),
    [
        ("keras_as_run", 16, 1, 5),  # the published code's learner
        ("keras_as_run", 16, 2, 4),
        ("keras_as_run", 1, 2, 8),
        ("paper", 16, 3, 8),
        ("paper", 1, 1, 40),  # the paper learner
        ("paper", 1, 3, 40),
        ("paper", 1, 7, 10),  # Adam in pieces
    ],
)
def test_a_learner_computes_what_the_code_before_computed(
    reference, network_name, steps, k, rounds
):
    cfg = AgentConfig(
        memory_size=100,
        network=network_name,
        updates_per_decision=steps,
        update_batch=1 if steps > 1 else None,
        target_update_every=3,
    )
    torch.manual_seed(0)
    now = run_learner(cfg, k, rounds)
    reference()
    torch.manual_seed(0)
    before = run_learner(cfg, k, rounds)
    assert now["losses"] == before["losses"] and now["act"] == before["act"]
    for key in ("online", "target", "exp_avg", "exp_avg_sq", "steps"):
        assert_bitwise(now[key], before[key])


# ------------------------------------------------------------------------------------- Adam
def test_the_raised_second_moment_gives_every_denominator_its_plain_bits():
    """Every float32 v in [0, SQRT_FLOOR] (and the binade above it), at the first step (the
    smallest bias correction, the least margin) and later ones: sqrt(max(v, SQRT_FLOOR)) / c2
    + eps is sqrt(v) / c2 + eps."""
    assert _floor_is_exact(0.999, 1e-8)
    assert not _floor_is_exact(0.999, 0.0) and not _floor_is_exact(0.999, 1e-30)
    steps = torch.tensor([[1.0], [2.0], [1e6]], dtype=torch.float64)
    c2 = (1 - 0.999**steps).sqrt().to(torch.float32)
    top = int(torch.tensor(SQRT_FLOOR, dtype=torch.float32).view(torch.int32)) + (1 << 23)
    chunk = 1 << 22
    for start in range(0, top, chunk):
        v = torch.arange(start, min(start + chunk, top), dtype=torch.int32).view(torch.float32)
        v = v.expand(len(steps), -1)
        plain = v.sqrt().div_(c2).add_(1e-8)
        raised = torch.clamp(v, min=SQRT_FLOOR).sqrt_().div_(c2).add_(1e-8)
        assert_bitwise(raised, plain)


def adam_stream(k: int, size: int, seed: int):
    """Gradients like the Keras network's: a fixed 40% always zero (weights of inputs a ReLU
    zeroed), a third of the rest zero now and then, the others each of its own magnitude over
    many binades (some squares reach denormals and zero), now and then all zero."""
    g = torch.Generator().manual_seed(seed)
    dead = torch.arange(k * size).view(k, size) % 5 < 2
    scale = 1e-3 * torch.exp(torch.randn(k, size, generator=g) * 10)

    def draw(step: int) -> torch.Tensor:
        grad = torch.randn(k, size, generator=g) * scale
        grad[dead | (torch.rand(k, size, generator=g) < 0.3)] = 0.0
        if step % 7 == 6:
            grad.zero_()
        return grad

    return draw


@pytest.mark.parametrize(
    ("k", "size"),
    [
        (1, 1_940_294),  # the Keras network's parameters: in pieces
        (4, 2 * PIECE + 31),  # in pieces, agents' rows ending inside pieces
        (3, PIECES_FROM // 3 + 1),
        (5, 81_222),  # the paper network's: in one call
        (2, PIECE - 5),
        (1, 17),
    ],
)
@pytest.mark.parametrize("threads", [1, 2])
def test_adam_piece_by_piece_and_in_place_is_adam_as_it_was(k, size, threads):
    """Every agent stepping (piece by piece on one thread, in one call on two) and subsets
    stepping, against the step as it was: parameters, moments and step counts bit for bit."""
    torch.set_num_threads(threads)
    start = torch.randn(k, size, generator=torch.Generator().manual_seed(1))
    new, old = StackedAdam(start.clone(), lr=0.00025), StackedAdam(start.clone(), lr=0.00025)
    draw = adam_stream(k, size, seed=k * size)
    for step in range(12):
        grad = draw(step)
        mask = torch.ones(k, dtype=torch.bool)
        if k > 1 and step % 4 == 3:
            mask[step % k] = False
        new.step(grad, mask)
        reference_adam_step(old, grad, mask)
    for name in ("params", "exp_avg", "exp_avg_sq", "steps"):
        assert_bitwise(getattr(new, name), getattr(old, name))
    v = new.exp_avg_sq
    assert bool((v == 0).any())  # the cases the raised sqrt is for
    if v.numel() > 1000:
        assert bool(((v > 0) & (v < SQRT_FLOOR)).any())


def test_adam_goes_piece_by_piece_only_where_that_is_bitwise_and_pays():
    big = (2, PIECES_FROM // 2)
    adam = StackedAdam(torch.zeros(big), lr=0.1)
    assert adam._in_pieces(torch.zeros(big))
    assert not adam._in_pieces(torch.zeros(big[::-1]).t())
    assert not StackedAdam(torch.zeros(2, 10), lr=0.1)._in_pieces(torch.zeros(2, 10))
    torch.set_num_threads(2)
    assert not adam._in_pieces(torch.zeros(big))
    plan = StackedAdam(torch.zeros(3, PIECE + 7), lr=0.1)._plan()
    assert [(a, b) for a, b, _ in plan] == [
        (i * PIECE, min((i + 1) * PIECE, 3 * (PIECE + 7))) for i in range(4)
    ]
    assert plan[1][2] == [(0, 0, 7), (1, 7, PIECE)]
