"""Adam over K agents' flat parameters at once, each agent with its own step count.

`torch.optim.Adam` steps every parameter it holds; here an agent whose memories are not ready
yet (or that has finished) must not move at all, so the step takes a mask. The arithmetic is
Adam's (Kingma and Ba; PyTorch's defaults: betas 0.9 and 0.999, eps 1e-8, no weight decay),
elementwise, so an agent's parameters do not depend on the others'.

The step is the same sequence of torch operations on every element whichever way it runs (all
agents in place, a subset on gathered copies, or all agents piece by piece: `_step_in_pieces`);
tests/test_agents_learner.py checks each against the plain one-call step, bit for bit.

With `fused` (`agent.kernels=fused`) the step is torch's own fused Adam kernel instead, one
pass over each agent's row (`torch.optim.adam.adam(fused=True)`, each row with its own step
count): a fraction of the ten passes' memory traffic, the same Adam, other rounding.
"""

from __future__ import annotations

import math

import torch
from torch.optim.adam import adam as functional_adam

# sqrt(v) is torch.sqrt, which on CPU is MKL's vsSqrt: not correctly rounded (it differs from
# IEEE sqrt on ~0.6% of float32 inputs), so no other sqrt may replace it, and ~13x slower on
# zeros and denormals than on normal numbers; a second moment that never saw a non-zero
# gradient (over half of the Keras network's head.0: the inputs a ReLU zeroed) is zero. Every
# v <= SQRT_FLOOR gives sqrt(v) <= 2^-60 and sqrt(v) / c2 <= 2^-60 / sqrt(0.001) < 3e-17 (c2,
# sqrt(1 - beta2^t), is smallest at the first step), far below half a unit in the last place of
# eps = 1e-8 in float32 (4.4e-16): the denominator is eps whether v or SQRT_FLOOR goes into
# the sqrt. So v goes in raised to SQRT_FLOOR, a normal number, bit for bit the same result
# (checked for every float32 v <= SQRT_FLOOR at several steps in tests/test_agents_learner.py).
# `_floor_is_exact` checks that margin for other eps and beta2; where it fails, the plain sqrt.
SQRT_FLOOR = 2.0**-120

# Elements per piece of `_step_in_pieces`: a piece's gradient, moments, parameters and scratch
# (5 x 256 kB) stay in a core's 2 MB L2 cache through the step's ten operations. A multiple of
# every CPU vector loop's stride (2 x 16 floats with AVX-512), which the bitwise argument needs.
PIECE = 1 << 16
# Pieces pay where the state does not fit in that cache, from 2 MB per tensor (the Keras
# network's 1.94M parameters at any K; the paper network's 81k from K = 7). Below it the ten
# more operations per piece cost more than they save (+90 us a step for the paper's at K = 1).
PIECES_FROM = 1 << 19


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
        self._scratch: torch.Tensor | None = None  # the denominator, then the update
        self._pieces: list | None = None  # _step_in_pieces' plan, and its views:
        self._views: list | None = None
        self._views_key: tuple | None = None
        self._grad_views: list[torch.Tensor] = []
        self._large = (  # a state worth stepping in pieces, on CPU
            params.numel() >= PIECES_FROM and params.device.type == "cpu" and params.is_contiguous()
        )

    @torch.no_grad()
    def step(self, grad: torch.Tensor, mask: torch.Tensor) -> None:
        """One Adam step for the agents where `mask` (K,) is True; the others are untouched."""
        if self.fused:
            self._fused_step(mask.nonzero().flatten().tolist(), grad)
        elif bool(mask.all()):
            if self._in_pieces(grad):
                self._step_in_pieces(grad)
            else:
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

    def _step_in_pieces(self, grad: torch.Tensor) -> None:
        """`_step` for every agent: the same operations, on consecutive PIECE-element pieces of
        the flat (K x P) state in turn, so that a piece stays in the core's cache from the
        first operation to the last instead of every operation streaming the whole state
        through memory (the Keras network's is 4 x 7.7 MB per agent).

        Each element gets the bits it gets in `_step`: every operation is elementwise, and
        torch's CPU loops, which take 2 x (vector width) elements at a time and finish a call's
        last (n mod that) elements with scalar code (which could round differently: lerp's
        vector code is a fused multiply-add), see the same split, since pieces start at
        multiples of PIECE and the last ends where the state does. Division by and
        multiplication with an agent's correction (one IEEE operation, vector or not) go per
        agent's part of a piece. Only on one CPU thread: with more, torch splits a call
        between threads at its own points."""
        pieces = self._piece_views(grad)
        self.steps += 1
        step_size, correction2_sqrt = self._corrections(self.steps, grad.dtype)
        self._step_size.copy_(step_size)  # the parts' views read them
        self._correction2_sqrt.copy_(correction2_sqrt)
        weight1, weight2 = 1 - self.beta1, 1 - self.beta2
        for gp, mp, vp, pp, denom, parts in pieces:
            mp.lerp_(gp, weight1)
            vp.mul_(self.beta2).addcmul_(gp, gp, value=weight2)
            self._sqrt(vp, denom)
            for part, c2, _ in parts:
                part.div_(c2)
            denom.add_(self.eps)
            torch.div(mp, denom, out=denom)
            for part, _, size in parts:
                part.mul_(size)
            pp.sub_(denom)

    def _in_pieces(self, grad: torch.Tensor) -> bool:
        return (
            self._large
            and torch.get_num_threads() == 1
            and grad.is_contiguous()
            and grad.shape == self.params.shape
        )

    def _plan(self) -> list[tuple[int, int, list[tuple[int, int, int]]]]:
        """(start, stop, [(agent, lo, hi) relative to start]) of every piece of the state."""
        if self._pieces is None:
            agents, size = self.params.shape
            self._pieces = []
            for start in range(0, agents * size, PIECE):
                stop = min(start + PIECE, agents * size)
                parts = [
                    (a, max(start, a * size) - start, min(stop, (a + 1) * size) - start)
                    for a in range(start // size, (stop - 1) // size + 1)
                ]
                self._pieces.append((start, stop, parts))
        return self._pieces

    def _piece_views(self, grad: torch.Tensor) -> list[tuple]:
        """Each piece's (gradient, m, v, parameters, scratch, [(scratch part, sqrt of the
        agent's correction, its step size)]) as views, made once (the gradient's again when it
        is another tensor): slicing anew costs ~15 us a piece, a tenth of the step."""
        key = (grad.data_ptr(), grad.shape, grad.stride())
        if self._views is None:
            agents = self.params.shape[0]
            dtype, device = self.params.dtype, self.params.device
            self._scratch = torch.empty(PIECE, dtype=dtype, device=device)
            self._step_size = torch.empty(agents, 1, dtype=dtype, device=device)
            self._correction2_sqrt = torch.empty(agents, 1, dtype=dtype, device=device)
            p, m, v = self.params.view(-1), self.exp_avg.view(-1), self.exp_avg_sq.view(-1)
            self._views = []
            for start, stop, parts in self._plan():
                denom = self._scratch[: stop - start]
                agent_parts = [
                    (denom[lo:hi], self._correction2_sqrt[a], self._step_size[a])
                    for a, lo, hi in parts
                ]
                self._views.append(
                    [m[start:stop], v[start:stop], p[start:stop], denom, agent_parts]
                )
        if self._views_key != key:
            g = grad.view(-1)
            self._grad_views = [g[start:stop] for start, stop, _ in self._plan()]
            self._views_key = key
        return [(gp, *views) for gp, views in zip(self._grad_views, self._views, strict=True)]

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
