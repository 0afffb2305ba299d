"""The convolutions' window copies, compiled (numba): the same values as torch's strided ops.

Two of the paper network's per-update costs are strided copies that torch runs element by
element through its generic iterator: the first convolution's 4 x 2 windows of the grid (an
`unfold` with an innermost run of 2 floats, ~0.2 ms per K = 5 batch) and the backward of the
second convolution's row windows (four shifted adds of (n, 39, 128) blocks, ~0.5 ms). Here each
is one loop over the output: ~5x and ~3x faster. Nothing is computed differently: the windows
are copies, and the fold adds each output element's terms in the order the four shifted adds
did, ((0 + block 3) + block 2) + block 1) + block 0 as far as the row has them, in float32 (the
sum of a float32 and a float32 is the IEEE one in numba as in torch; no fastmath), so -0.0
terms give +0.0 as torch's zero-filled sum does. tests/test_agents_network.py checks both
against the torch ops bitwise.
"""

from __future__ import annotations

import numpy as np
from numba import njit

jit = njit(cache=True)


@jit
def grid_windows(grid, out):
    """out[n, r, c, 2 kh + kw] = grid[n, r + kh, c + kw]: the (n, 45, 3) grids' 4 x 2
    windows, (n, 42, 2, 8), as `grid.unfold(1, 4, 1).unfold(2, 2, 1)` orders them."""
    rows, columns = out.shape[1], out.shape[2]
    for i in range(grid.shape[0]):
        for r in range(rows):
            for c in range(columns):
                for kh in range(4):
                    for kw in range(2):
                        out[i, r, c, 2 * kh + kw] = grid[i, r + kh, c + kw]


@jit
def fold_row_windows(grad, out):
    """The gradient of the row windows' input: grad (n, rows, 4 w) of the windows, each the
    rows r..r+3 side by side, summed back onto (n, rows + 3, w), in `_RowWindows`' order."""
    rows, width = grad.shape[1], out.shape[2]
    for i in range(grad.shape[0]):
        for r in range(rows + 3):
            for j in range(width):
                total = np.float32(0.0)
                for k in range(3, -1, -1):
                    if 0 <= r - k < rows:
                        total += grad[i, r - k, k * width + j]
                out[i, r, j] = total
