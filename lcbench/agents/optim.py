"""Adam over K agents' flat parameters at once, each agent with its own step count.

`torch.optim.Adam` steps every parameter it holds; here an agent whose memories are not ready
yet (or that has finished) must not move at all, so the step takes a mask. The arithmetic is
Adam's (Kingma and Ba; PyTorch's defaults: betas 0.9 and 0.999, eps 1e-8, no weight decay),
elementwise, so an agent's parameters do not depend on the others'.
"""

from __future__ import annotations

import torch


class StackedAdam:
    def __init__(
        self,
        params: torch.Tensor,
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.params = params  # (K, P), updated in place
        self.lr, (self.beta1, self.beta2), self.eps = lr, betas, eps
        self.exp_avg = torch.zeros_like(params)
        self.exp_avg_sq = torch.zeros_like(params)
        self.steps = torch.zeros(params.shape[0], 1, dtype=torch.float64, device=params.device)

    @torch.no_grad()
    def step(self, grad: torch.Tensor, mask: torch.Tensor) -> None:
        """One Adam step for the agents where `mask` (K,) is True; the others are untouched."""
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
        step_size = (self.lr / (1 - self.beta1**steps)).to(g.dtype)
        correction2_sqrt = (1 - self.beta2**steps).sqrt().to(g.dtype)
        denom = v.sqrt().div_(correction2_sqrt).add_(self.eps)
        update = torch.div(m, denom).mul_(step_size)
        if everyone:  # m and v are the state itself
            self.params.sub_(update)
            return
        self.params[rows] = self.params[rows] - update
        self.exp_avg[rows] = m
        self.exp_avg_sq[rows] = v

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
