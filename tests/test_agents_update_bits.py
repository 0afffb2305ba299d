"""The learner's cheaper update paths compute what the plain ones computed, bit for bit.

The published code's learner (agent=original_code: the Keras network, 16 steps of one
transition per decision) spends its time streaming its 1.94M parameters, their gradients and
Adam's moments; its update was made cheaper without changing a bit of what it computes (the
reference runs are keyed by lcbench.semantics.LEARNER, which did not move). Each shortcut is
checked here against the code as it was (commit 24d3604), kept below as the reference: the
linear layer and its weight gradient written into the flat gradient buffer (`_Linear`), the
flat gradient, Adam's sqrt of a raised second moment, Adam compiled, and whole learners
of both networks with both update shapes: losses, actions, weights, target weights, Adam's
moments and step counts.

One thing is not as it was: the one-row layer's input gradient. The code before took it in one
batched product over the K agents, which for the Keras network's head.0 (and misaligned
weights) rounded differently from K = 1, so a seed of the published code's learner depended on
K. Each agent now takes its own K = 1 product; that is what it is compared with (K = 1 of that
learner, the only one any committed run used, is unchanged).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import lcbench.agents.network as network
from lcbench.agents import adam_kernels, optim
from lcbench.agents.dqn import DQNLearner
from lcbench.agents.optim import SQRT_FLOOR, StackedAdam, _floor_is_exact
from lcbench.agents.replay import Transitions
from lcbench.config import AgentConfig

pytestmark = pytest.mark.usefixtures("one_thread")


# ---------------------------------------------------------------- the code before, as reference
def reference_linear(x, weight, bias, into=None, own_layout=True):
    return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))


def reference_flat_grad(self, grads):
    """The concatenation of the gradients, in the flat layout (its padding zero)."""
    rows = torch.cat([g.reshape(self.agents, -1) for g in grads], dim=1)
    return torch.stack([network.unpacked(row, self.network) for row in rows])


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


def assert_bitwise_but_zeros_sign(a: torch.Tensor, b: torch.Tensor) -> None:
    assert_bitwise(torch.where(a == 0, 0.0, a), torch.where(b == 0, 0.0, b))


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
        ("keras_as_run", 16, 1, 5),  # the published code's learner (K > 1: see below)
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


# ------------------------------------------------------------------------- the linear layer
# (M rows per agent, in, out) of every layer `_Linear` takes, in the paper network at batch 16
# (conv2 and conv3 over 16 x 39 positions) and the published code's at batch 1 (61 x 41), and
# the one-row heads of the code's single-transition steps (and a misaligned width, 123).
LAYER_SHAPES = [
    (624, 512, 64),
    (624, 64, 3),
    (16, 120, 256),
    (16, 256, 64),
    (16, 64, 3),
    (2501, 16, 64),
    (2501, 64, 3),
    (1, 7506, 256),
    (1, 256, 64),
    (1, 64, 3),
    (1, 123, 256),
]


@pytest.mark.parametrize("into", [False, True])
@pytest.mark.parametrize("k", [1, 2, 3, 5, 6])
@pytest.mark.parametrize(("rows", "features", "out"), LAYER_SHAPES)
def test_the_linear_layer_is_autograds_baddbmm_bit_for_bit(k, rows, features, out, into):
    """Forward and all three gradients of `_Linear` against autograd's baddbmm, with the
    ReLU'd inputs (many +0) and signed upstream gradients (with zeros) of the real network;
    the weight's gradient into a new tensor or into a view of a wider (K, P) buffer."""
    g = torch.Generator().manual_seed(k * features + out + rows)
    buffer = torch.full((k, out * features + 1000), float("nan"))
    view = buffer[:, 500 : 500 + out * features].view(k, out, features) if into else None
    for _ in range(2 if rows > 1 else 3):
        x = torch.relu(torch.randn(k, rows, features, generator=g)).requires_grad_()
        weight = torch.randn(k, out, features, generator=g).requires_grad_()
        bias = torch.randn(k, out, generator=g).requires_grad_()
        upstream = torch.randn(k, rows, out, generator=g)
        upstream[torch.rand(k, rows, out, generator=g) < 0.3] = 0.0
        expected = reference_linear(x, weight, bias)
        with torch.enable_grad():
            got = network._linear(x, weight, bias, view)
        assert_bitwise(got, expected)
        grads = torch.autograd.grad(got, (x, weight, bias), upstream)
        plain = list(torch.autograd.grad(expected, (x, weight, bias), upstream))
        if rows == 1:  # the input's gradient: each agent's as alone
            plain[0] = torch.cat(
                [
                    torch.autograd.grad(
                        reference_linear(x[a : a + 1], weight[a : a + 1], bias[a : a + 1]),
                        x,
                        upstream[a : a + 1],
                    )[0][a : a + 1]
                    for a in range(k)
                ]
            )
        for i, (a, b) in enumerate(zip(grads, plain, strict=True)):
            if i == 1:
                # the other orientation (and, into a strided buffer, MKL) may give a product's
                # -0 where autograd's gave +0; Adam's state cannot see a zero's sign (below)
                assert_bitwise_but_zeros_sign(a, b)
            else:
                assert_bitwise(a, b)
        if into:
            assert network._same(grads[1], view)
        assert bool(buffer[:, :500].isnan().all() and buffer[:, -500:].isnan().all())


def test_the_first_convolution_stays_autograds_where_the_other_orientation_rounds_otherwise(
    monkeypatch,
):
    """conv.0 (8 inputs) is taken by autograd's baddbmm: MKL's g^T x for its weight's gradient
    rounds otherwise than x^T g on the CPUs measured, and `_Linear` would take g^T x. What this
    pins is that the network never routes conv.0 through `_Linear`, whatever MKL does."""
    calls = []
    original = network._Linear.apply
    monkeypatch.setattr(
        network._Linear, "apply", lambda x, *a: calls.append(x.shape) or original(x, *a)
    )
    net = network.StackedQNet.from_nets([network.LaneChangeQNet() for _ in range(2)])
    net(torch.rand(2, 16, 45, 3), torch.rand(2, 16, 3)).sum().backward()
    assert calls == [(2, 16 * 39, 512), (2, 16 * 39, 64), (2, 16, 120), (2, 16, 256), (2, 16, 64)]


def test_only_gradients_take_the_linear_layer(monkeypatch):
    calls = []
    monkeypatch.setattr(network._Linear, "apply", lambda *a: calls.append(1) or 0)
    x, w, b = torch.rand(2, 1, 5), torch.rand(2, 4, 5), torch.rand(2, 4)
    rows = x.expand(2, 3, 5)
    network._linear(x, w, b)
    network._linear(rows, w, b)
    assert calls == [1, 1]
    with torch.no_grad():
        assert_bitwise(network._linear(x, w, b), reference_linear(x, w, b))
        assert_bitwise(network._linear(rows, w, b), reference_linear(rows, w, b))
    assert_bitwise(network._linear(rows, w, b, own_layout=False), reference_linear(rows, w, b))
    assert calls == [1, 1]


def test_the_flat_gradient_is_the_concatenation_of_the_gradients():
    """Weight gradients transposed as autograd's come (head.0's large enough for the blocked
    copy), or contiguous, or already in the buffer as `_Linear` writes them."""
    g = torch.Generator().manual_seed(0)
    nets = [network.LaneChangeQNet("keras_as_run") for _ in range(3)]
    stacked = network.StackedQNet.from_nets(nets)
    views = stacked._grad_views()
    for in_buffer in (set(), {8}, {6, 8, 10}):
        grads = []
        for i, (_, shape) in enumerate(network.layout("keras_as_run")):
            if i in in_buffer:
                grads.append(views[i].copy_(torch.randn(3, *shape, generator=g)))
            elif len(shape) == 2:  # as a weight's gradient comes out of bmm: transposed
                grads.append(torch.randn(3, shape[1], shape[0], generator=g).transpose(1, 2))
            else:
                grads.append(torch.randn(3, *shape, generator=g))
        assert grads[6].shape[1:] == (256, 7506)
        assert (grads[6].stride(1) == 1) == (6 not in in_buffer)  # transposed
        expected = reference_flat_grad(stacked, grads)
        assert_bitwise(stacked.flat_grad(grads), expected)


def test_the_online_networks_weight_gradients_are_written_into_its_buffer(monkeypatch):
    copies = []
    monkeypatch.setattr(network, "_blocked_copy", lambda g: copies.append(g.shape) or False)
    cfg = AgentConfig(memory_size=50, network="keras_as_run", updates_per_decision=16)
    learner = DQNLearner(cfg, seeds=[1, 2])
    draw = stream(2, seed=0)
    for _ in range(20):
        learner.store(draw(), [0, 1])
    learner.update([0, 1])
    views = learner.online._grad_views()
    assert learner.target._grad is None  # the target network has none
    q = learner.online(draw().grid[:, None], draw().ego[:, None])
    params = list(learner.online.params.values())
    grads = torch.autograd.grad(q.sum(), params)
    same = [network._same(g, v) for g, v in zip(grads, views, strict=True)]
    assert same == [False, False] + [True, False] * 5  # all weights but conv.0's
    assert (2, 256, 7506) not in copies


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
        (1, 1_940_294),  # the Keras network's parameters
        (4, 2 * adam_kernels.CHUNK + 31),  # agents' rows ending inside a chunk
        (3, 174_763),
        (5, 81_222),  # the paper network's
        (2, adam_kernels.CHUNK - 5),
        (1, 17),
    ],
)
@pytest.mark.parametrize("threads", [1, 2])
def test_adam_compiled_and_in_torch_operations_is_adam_as_it_was(k, size, threads):
    """Every agent stepping and subsets stepping (compiled on one thread, torch's operations
    on two), against the step as it was: parameters, moments and step counts bit for bit."""
    torch.set_num_threads(threads)
    start = torch.randn(k, size, generator=torch.Generator().manual_seed(1))
    new, old = StackedAdam(start.clone(), lr=0.00025), StackedAdam(start.clone(), lr=0.00025)
    draw = adam_stream(k, size, seed=k * size)
    for step in range(12):
        grad = draw(step)
        mask = torch.ones(k, dtype=torch.bool)
        if k > 1 and step % 4 == 3:
            mask[step % k] = False
        assert new._compiled(grad) == (threads == 1)
        new.step(grad, mask)
        reference_adam_step(old, grad, mask)
    for name in ("params", "exp_avg", "exp_avg_sq", "steps"):
        assert_bitwise(getattr(new, name), getattr(old, name))
    v = new.exp_avg_sq
    assert bool((v == 0).any())  # the cases the raised sqrt is for
    if v.numel() > 1000:
        assert bool(((v > 0) & (v < SQRT_FLOOR)).any())


def test_adam_is_compiled_only_where_it_gives_torchs_bits():
    state = (2, 1000)
    adam = StackedAdam(torch.zeros(state), lr=0.1)
    assert optim.compiled_gives_torchs_bits()  # on this machine: else the compiled step is idle
    assert adam._compiled(torch.zeros(state))
    assert not adam._compiled(torch.zeros(state[::-1]).t())  # not contiguous
    assert not StackedAdam(torch.zeros(state, dtype=torch.float64), lr=0.1)._compiled(
        torch.zeros(state, dtype=torch.float64)
    )
    torch.set_num_threads(2)
    assert not adam._compiled(torch.zeros(state))


def test_the_check_refuses_a_compiled_step_that_rounds_otherwise(monkeypatch):
    """A compiled step with IEEE's correctly rounded sqrt in place of MKL's (or any other
    rounding) fails the once-per-process check, so torch's operations run instead; so does a
    torch without MKL's sqrt."""
    assert optim.compiled_gives_torchs_bits.__wrapped__()

    def ieee_sqrt_rows(p, g, m, v, rows, step_size, c2, w1, b2, w2, eps, floor, scratch):
        for a in rows:
            ga, ma, va = (torch.from_numpy(x[a]) for x in (g, m, v))
            ma.lerp_(ga, float(w1))
            va.mul_(float(b2)).addcmul_(ga, ga, value=float(w2))
            root = torch.from_numpy(np.sqrt(np.maximum(v[a], floor)))
            update = ma / (root / float(c2[a]) + float(eps)) * float(step_size[a])
            torch.from_numpy(p[a]).sub_(update)

    monkeypatch.setattr(adam_kernels, "adam_rows", ieee_sqrt_rows)
    assert not optim.compiled_gives_torchs_bits.__wrapped__()
    monkeypatch.setattr(adam_kernels, "AVAILABLE", False)
    assert not optim.compiled_gives_torchs_bits.__wrapped__()


@pytest.mark.parametrize(("k", "size"), [(1, 524_291), (3, 1000)])
def test_adams_state_does_not_see_the_sign_of_a_zero_gradient(k, size):
    """m starts +0 and lerp(+0, +-0, w) is +0; g*g is +0 whichever the sign: a gradient's -0
    in place of +0 leaves the parameters, moments and step counts bit for bit as they were."""
    start = torch.randn(k, size, generator=torch.Generator().manual_seed(2))
    plus, minus = StackedAdam(start.clone(), lr=0.01), StackedAdam(start.clone(), lr=0.01)
    draw = adam_stream(k, size, seed=3)
    for step in range(10):
        grad = draw(step)
        flipped = torch.where(grad == 0, -0.0, grad)
        assert bool(torch.signbit(flipped[grad == 0]).all())
        mask = torch.ones(k, dtype=torch.bool)
        mask[0] = k == 1 or step % 3 > 0
        plus.step(grad, mask)
        minus.step(flipped, mask)
    for name in ("params", "exp_avg", "exp_avg_sq", "steps"):
        assert_bitwise(getattr(plus, name), getattr(minus, name))
    assert not bool(torch.signbit(plus.exp_avg[plus.exp_avg == 0]).any())
