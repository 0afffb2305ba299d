"""The paper's state: a 45 x 3 occupancy-speed grid over the three lanes, plus a 3-vector."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

ROWS = 45
EGO_ROWS = slice(28, 32)
CAR_ROWS = 4
ANCHOR_ROW = 27
ROW_M = 2.0
AHEAD_ROWS = slice(0, 28)
SPEED_SCALE_MPH = 100.0
SPEED_LIMIT_SCALE_MPH = 50.0


def observation_space(lanes: int = 3) -> spaces.Dict:
    return spaces.Dict(
        {
            "grid": spaces.Box(-1.0, 1.0, shape=(ROWS, lanes), dtype=np.float32),
            "ego": spaces.Box(0.0, 1.1, shape=(3,), dtype=np.float32),
        }
    )


def encode(
    ego_x: float,
    ego_lane: int,
    ego_speed_mph: float,
    cars_x: np.ndarray,
    cars_lane: np.ndarray,
    cars_speed_mph: np.ndarray,
    lanes: int = 3,
) -> dict[str, np.ndarray]:
    """Encode a scene exactly as the original code does.

    A car at gap ds = x_car - x_ego starts at row q = 27 - floor(ds / 2) and fills rows q..q+3
    of its lane's column, clipped to the grid; the ego fills rows 28..31 first and other cars
    overwrite it. Cells hold speed / 100, positive for the ego and negative for others.
    """
    grid = np.ones((ROWS, lanes), dtype=np.float32)
    grid[EGO_ROWS, ego_lane] = ego_speed_mph / SPEED_SCALE_MPH
    first = first_rows(ego_x, cars_x)
    visible = in_grid(first)
    for q, lane, speed in zip(
        first[visible],
        np.asarray(cars_lane)[visible],
        np.asarray(cars_speed_mph)[visible],
        strict=True,
    ):
        grid[max(q, 0) : min(q + CAR_ROWS, ROWS), lane] = -speed / SPEED_SCALE_MPH
    ego = np.array(
        [ego_speed_mph / SPEED_LIMIT_SCALE_MPH, float(ego_lane > 0), float(ego_lane < lanes - 1)],
        dtype=np.float32,
    )
    return {"grid": grid, "ego": ego}


def first_rows(ego_x: float, cars_x: np.ndarray) -> np.ndarray:
    """The grid row where each car starts (27 - floor(gap / 2)), before clipping."""
    return ANCHOR_ROW - np.floor((np.asarray(cars_x) - ego_x) / ROW_M).astype(int)


def in_grid(first: np.ndarray) -> np.ndarray:
    """Which cars cover at least one row of the grid: the cars the ego senses."""
    return (first + CAR_ROWS > 0) & (first < ROWS)


def lane_ahead_is_empty(grid: np.ndarray, lane: int) -> bool:
    """True when rows 0..27 of the lane's column hold no car (nothing within ~56 m ahead)."""
    return bool(np.all(grid[AHEAD_ROWS, lane] == 1.0))
