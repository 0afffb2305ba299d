"""The paper's Q-network (docs/paper.md) and its TorchRL actor."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import QValueActor

GRID_SHAPE = (45, 3)
N_ACTIONS = 3


class LaneChangeQNet(nn.Module):
    """Convolutions over the 1 x 45 x 3 grid, the 3-vector joined after them, 256-64-3 head."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(1, 64, (4, 2)),
            nn.ReLU(),
            nn.Conv2d(64, 64, (4, 2)),
            nn.ReLU(),
            nn.Conv2d(64, 3, (1, 1)),
            nn.ReLU(),
            nn.Flatten(),
        )
        conv_out = 3 * (GRID_SHAPE[0] - 6) * (GRID_SHAPE[1] - 2)  # 3 x 39 x 1
        self.head = nn.Sequential(
            nn.Linear(conv_out + 3, 256),
            nn.ReLU(),
            nn.Linear(256, 64),
            nn.ReLU(),
            nn.Linear(64, N_ACTIONS),
        )

    def forward(self, grid: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        batch = grid.shape[:-2]
        x = self._convolutions(grid.reshape(-1, *GRID_SHAPE))
        x = torch.cat([x, ego.reshape(-1, 3)], dim=-1)
        return self.head(x).reshape(*batch, N_ACTIONS)

    def _convolutions(self, grid: torch.Tensor) -> torch.Tensor:
        """`self.conv(grid[:, None])`, computed as matrix products over unfolded windows.

        Same weights, same arithmetic (valid, stride 1); at these tiny sizes it is ~15% faster
        on one core than oneDNN's convolution, forward and backward (tests check equality).
        The first convolution's input (the observation) needs no gradient, so its windows keep
        autograd's unfold.
        """
        conv1, conv2, conv3 = self.conv[0], self.conv[2], self.conv[4]
        n, rows = grid.shape[0], GRID_SHAPE[0]
        windows = grid.unfold(1, 4, 1).unfold(2, 2, 1)  # n, 42, 2, 4, 2
        h = F.relu(
            F.linear(windows.reshape(n, rows - 3, 2, 8), conv1.weight.reshape(64, 8), conv1.bias)
        )
        windows = _RowWindows.apply(h)  # n, 39, 512: (channel, kh, kw) of 4 rows x 2 columns
        h = F.relu(F.linear(windows, conv2.weight.reshape(64, 512), conv2.bias))
        h = F.relu(F.linear(h, conv3.weight.reshape(3, 64), conv3.bias))  # n, 39, 3
        return h.transpose(1, 2).reshape(n, -1)  # channel-major, as nn.Flatten of (3, 39, 1)


class _RowWindows(torch.autograd.Function):
    """The second convolution's input windows, `h.unfold(1, 4, 1).permute(0, 1, 3, 4, 2)` as
    (n, rows - 3, 512), with a cheaper backward.

    Autograd's `unfold_backward` for these overlapping windows took ~0.6 ms of a 5 ms update;
    this backward sums the four overlapping row offsets with strided adds, from the last offset
    to the first, the order `unfold_backward` sums them in, so the gradient is bitwise the
    same (tested).
    """

    @staticmethod
    def forward(ctx, h: torch.Tensor) -> torch.Tensor:
        n, rows = h.shape[:2]
        return h.unfold(1, 4, 1).permute(0, 1, 3, 4, 2).reshape(n, rows - 3, -1)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        n, windows = grad.shape[:2]
        grad = grad.view(n, windows, 64, 4, 2).permute(0, 1, 4, 2, 3)  # n, 39, kw, c, kh
        out = grad.new_zeros(n, windows + 3, 2, 64)
        for kh in (3, 2, 1, 0):
            out[:, kh : kh + windows] += grad[..., kh]
        return out


def make_actor(net: LaneChangeQNet | None = None) -> QValueActor:
    """Greedy Q-value actor reading the env's `grid` and `ego` observation keys."""
    return QValueActor(
        net if net is not None else LaneChangeQNet(),
        in_keys=["grid", "ego"],
        spec=Categorical(N_ACTIONS),
    )
