"""Adam over K agents' flat parameters at once, each agent with its own step count.

`torch.optim.Adam` steps every parameter it holds; here an agent whose memories are not ready
yet (or that has finished) must not move at all, so the step takes a mask. The arithmetic is
Adam's (Kingma and Ba; PyTorch's defaults: betas 0.9 and 0.999, eps 1e-8, no weight decay),
elementwise, so an agent's parameters do not depend on the others'.

The reference step is a sequence of torch operations (`_step`: all agents in place, or a
subset on gathered copies). On the CPU on one thread the same arithmetic runs compiled instead
(`adam_kernels`: one pass through the state instead of ten, 0.6-0.7x the time), where a check
once per process finds it gives the torch operations' bits (`compiled_gives_torchs_bits`);
tests/test_agents_learner.py and tests/test_agents_update_bits.py check both against the step
as it was, bit for bit.

With `fused` (`agent.kernels=fused`) the step is torch's own fused Adam kernel instead, one
pass over each agent's row (`torch.optim.adam.adam(fused=True)`, each row with its own step
count): the same Adam, other rounding (its sqrt is not MKL's).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch.optim.adam import adam as functional_adam

from lcbench.agents import adam_kernels

# sqrt(v) is torch.sqrt, which on CPU is MKL's vmsSqrt: not correctly rounded (it differs from
# IEEE sqrt on 17-20% of float32 inputs on the AMD EPYC here), so no other sqrt may replace it
# (the compiled step calls the same function, `adam_kernels`), and ~13x slower on
# zeros and denormals than on normal numbers; a second moment that never saw a non-zero
# gradient (over half of the Keras network's head.0: the inputs a ReLU zeroed) is zero. Every
# v <= SQRT_FLOOR gives sqrt(v) <= 2^-60 and sqrt(v) / c2 <= 2^-60 / sqrt(0.001) < 3e-17 (c2,
# sqrt(1 - beta2^t), is smallest at the first step), far below half a unit in the last place of
# eps = 1e-8 in float32 (4.4e-16): the denominator is eps whether v or SQRT_FLOOR goes into
# the sqrt. So v goes in raised to SQRT_FLOOR, a normal number, bit for bit the same result
# (checked for every float32 v <= SQRT_FLOOR at several steps in tests/test_agents_learner.py).
# `_floor_is_exact` checks that margin for other eps and beta2; where it fails, the plain sqrt.
SQRT_FLOOR = 2.0**-120


def _floor_is_exact(beta2: float, eps: float) -> bool:
    """sqrt(SQRT_FLOOR) / c2 at the first step (with a factor 1.001 for sqrt's and the
    division's rounding) below a quarter of eps's unit in the last place: adding it to eps
    gives eps."""
    if not (0.0 < beta2 < 1.0 and eps > 0.0):
        return False
    return 2.0**-60 * 1.001 / math.sqrt(1.0 - beta2) < eps * 2.0**-26


class StackedAdam:
    def __init__(
        self,
        params: torch.Tensor,
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        fused: bool = False,
    ) -> None:
        self.params = params  # (K, P), updated in place
        self.lr, (self.beta1, self.beta2), self.eps = lr, betas, eps
        self.fused = fused
        self.exp_avg = torch.zeros_like(params)
        self.exp_avg_sq = torch.zeros_like(params)
        self.steps = torch.zeros(params.shape[0], 1, dtype=torch.float64, device=params.device)
        self._floor = _floor_is_exact(self.beta2, eps)
        self._scratch: np.ndarray | None = None  # the compiled step's chunk of square roots

    @torch.no_grad()
    def step(self, grad: torch.Tensor, mask: torch.Tensor) -> None:
        """One Adam step for the agents where `mask` (K,) is True; the others are untouched."""
        if self.fused:
            self._fused_step(mask.nonzero().flatten().tolist(), grad)
        elif self._compiled(grad):
            self._compiled_step(grad, mask)
        else:
            self._torch_step(grad, mask)

    def _torch_step(self, grad: torch.Tensor, mask: torch.Tensor) -> None:
        if bool(mask.all()):
            self._step(slice(None), grad)
        elif bool(mask.any()):
            self._step(mask.nonzero().flatten(), grad)

    def _step(self, rows, grad: torch.Tensor) -> None:
        """Every agent (rows a slice) works in place; a subset works on gathered copies. The
        arithmetic is the same either way, operation for operation."""
        everyone = isinstance(rows, slice)
        g = grad[rows]
        self.steps[rows] += 1
        steps = self.steps[rows]
        m = self.exp_avg[rows].lerp_(g, 1 - self.beta1)
        v = self.exp_avg_sq[rows].mul_(self.beta2).addcmul_(g, g, value=1 - self.beta2)
        step_size, correction2_sqrt = self._corrections(steps, g.dtype)
        denom = self._sqrt(v, torch.empty_like(v)).div_(correction2_sqrt).add_(self.eps)
        update = torch.div(m, denom, out=denom).mul_(step_size)
        if everyone:  # m and v are the state itself
            self.params.sub_(update)
            return
        self.params[rows] = self.params[rows] - update
        self.exp_avg[rows] = m
        self.exp_avg_sq[rows] = v

    def _fused_step(self, agents: list[int], grad: torch.Tensor) -> None:
        """torch's fused Adam on each of `agents`' rows: every row is a tensor of its own with
        its own step count (the kernel's bias corrections), so an agent's arithmetic does not
        depend on which others step with it."""
        if not agents:
            return
        steps = [self.steps[a, 0].to(self.params.dtype) for a in agents]  # the kernel adds 1
        functional_adam(
            [self.params[a] for a in agents],
            [grad[a] for a in agents],
            [self.exp_avg[a] for a in agents],
            [self.exp_avg_sq[a] for a in agents],
            [],
            steps,
            fused=True,
            amsgrad=False,
            beta1=self.beta1,
            beta2=self.beta2,
            lr=self.lr,
            weight_decay=0.0,
            eps=self.eps,
            maximize=False,
        )
        self.steps[agents] += 1

    def _compiled(self, grad: torch.Tensor) -> bool:
        """Whether the compiled step takes this state: float32 on the CPU, contiguous, on one
        thread (with more, torch's operations run in parallel), where it gives torch's bits."""
        state = (self.params, grad, self.exp_avg, self.exp_avg_sq)
        return (
            all(t.device.type == "cpu" and t.dtype == torch.float32 for t in state)
            and all(t.is_contiguous() for t in state)
            and grad.shape == self.params.shape
            and torch.get_num_threads() == 1
            and compiled_gives_torchs_bits()
        )

    def _compiled_step(self, grad: torch.Tensor, mask: torch.Tensor) -> None:
        """`_step`'s operations for the agents in `mask`, compiled (`adam_kernels`)."""
        rows = mask.nonzero().flatten()
        if not len(rows):
            return
        self.steps[rows] += 1
        step_size, correction2_sqrt = self._corrections(self.steps, grad.dtype)
        if self._scratch is None:
            self._scratch = np.empty(adam_kernels.CHUNK, dtype=np.float32)
        adam_kernels.adam_rows(
            self.params.detach().numpy(),
            grad.detach().numpy(),
            self.exp_avg.numpy(),
            self.exp_avg_sq.numpy(),
            rows.numpy(),
            step_size.view(-1).numpy(),
            correction2_sqrt.view(-1).numpy(),
            np.float32(1 - self.beta1),  # each scalar as torch rounds it for a float32 tensor
            np.float32(self.beta2),
            np.float32(1 - self.beta2),
            np.float32(self.eps),
            np.float32(SQRT_FLOOR if self._floor else -np.inf),
            self._scratch,
        )

    def _corrections(self, steps: torch.Tensor, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """Adam's step size and the square root of its second bias correction, (K, 1): in
        float64 from the step counts, then cast to the parameters' dtype."""
        step_size = (self.lr / (1 - self.beta1**steps)).to(dtype)
        correction2_sqrt = (1 - self.beta2**steps).sqrt().to(dtype)
        return step_size, correction2_sqrt

    def _sqrt(self, v: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """sqrt(v) into `out`, v raised to SQRT_FLOOR first where that gives the same
        denominator (see SQRT_FLOOR)."""
        if self._floor:
            return torch.clamp(v, min=SQRT_FLOOR, out=out).sqrt_()
        return torch.sqrt(v, out=out)

    def state_dict(self, agent: int) -> dict:
        return {
            "exp_avg": self.exp_avg[agent].to("cpu", copy=True),
            "exp_avg_sq": self.exp_avg_sq[agent].to("cpu", copy=True),
            "steps": float(self.steps[agent]),
        }

    def load_state_dict(self, agent: int, state: dict) -> None:
        self.exp_avg[agent] = state["exp_avg"]
        self.exp_avg_sq[agent] = state["exp_avg_sq"]
        self.steps[agent] = state["steps"]


@functools.cache
def compiled_gives_torchs_bits() -> bool:
    """Whether the compiled step gives `_step`'s bits on this machine (its claims about torch's
    build and MKL, `adam_kernels`), checked once per process: three agents of 5,007 elements
    (gradients over many binades, a third of them zero, squares down to denormals), four steps,
    one with an agent masked; parameters, moments and step counts bit for bit."""
    if not adam_kernels.AVAILABLE:
        return False
    g = torch.Generator().manual_seed(0)
    start = torch.randn(3, 5007, generator=g)
    reference, compiled = StackedAdam(start.clone(), 1e-3), StackedAdam(start.clone(), 1e-3)
    for step in range(4):
        scale = 1e-3 * torch.exp(torch.randn(3, 5007, generator=g) * 10)
        grad = torch.randn(3, 5007, generator=g) * scale
        grad[:, ::3] = 0.0
        mask = torch.tensor([True, step != 2, True])
        reference._torch_step(grad, mask)
        compiled._compiled_step(grad, mask)
    names = ("params", "exp_avg", "exp_avg_sq", "steps")
    return all(_bits(getattr(reference, n)).equal(_bits(getattr(compiled, n))) for n in names)


def _bits(t: torch.Tensor) -> torch.Tensor:
    """A float tensor's bits as integers (telling -0.0 from +0.0 and NaN payloads apart)."""
    return t.view(torch.int64 if t.element_size() == 8 else torch.int32)
