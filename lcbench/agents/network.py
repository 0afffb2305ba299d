"""PAPER.md's Q-network and its TorchRL actor."""

from __future__ import annotations

import torch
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
        x = self.conv(grid.reshape(-1, 1, *GRID_SHAPE))
        x = torch.cat([x, ego.reshape(-1, 3)], dim=-1)
        return self.head(x).reshape(*batch, N_ACTIONS)


def make_actor(net: LaneChangeQNet | None = None) -> QValueActor:
    """Greedy Q-value actor reading the env's `grid` and `ego` observation keys."""
    return QValueActor(
        net if net is not None else LaneChangeQNet(),
        in_keys=["grid", "ego"],
        spec=Categorical(N_ACTIONS),
    )
