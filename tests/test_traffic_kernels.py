"""The compiled traffic kernels' own float rules: min and max pick what numpy's pick, signed
zeros included (numba's np.minimum picks the other one on a tie), in numpy's scalar and vector
loops alike. The kernels' laps are checked against the stock core in tests/test_fast_traffic.py."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from lcbench.env.ego import clip_command
from lcbench.env.traffic_kernels import maximum, minimum

VALUES = [0.0, -0.0, 1.0, -1.0, 2.5, math.inf, -math.inf, 5e-324]


def bits(value) -> int:
    return int(np.float64(value).view(np.int64))


@pytest.mark.parametrize(("ours", "numpys"), [(minimum, np.minimum), (maximum, np.maximum)])
def test_min_and_max_pick_as_numpy_does(ours, numpys):
    for a, b in itertools.product(VALUES, repeat=2):
        vector = numpys(np.full(67, a), np.full(67, b))  # SIMD body and scalar tail
        assert bits(ours(a, b)) == bits(numpys(a, b)) == bits(vector[0]) == bits(vector[-1])


def test_clip_command_keeps_numpys_signed_zero_at_a_standstill():
    """At speed 0 the lower bound is -0.0: braking from a standstill gives -0.0, as numpy's
    np.minimum(np.maximum(command, lower), upper) did."""
    assert bits(clip_command(-2.0, 0.0, 25.0, 1 / 15)) == bits(-0.0)
    assert clip_command(2.0, 25.0, 25.0, 1 / 15) == 0.0
    assert clip_command(2.0, 24.9, 25.0, 1 / 15) == pytest.approx(1.5)
