"""The bootstrap intervals on data whose answer is known."""

import math

import numpy as np
import pytest

from lcbench.report.bootstrap import bootstrap_ci, paired_difference_ci, unpaired_difference_ci


def test_constant_data_gives_zero_width_interval():
    iv = bootstrap_ci([3.5] * 7, seed=1)
    assert (iv.estimate, iv.low, iv.high, iv.n) == (3.5, 3.5, 3.5, 7)
    assert iv.width == 0.0


def test_large_normal_sample_matches_normal_theory():
    rng = np.random.default_rng(42)
    mu, sigma, n = 5.0, 2.0, 4000
    x = rng.normal(mu, sigma, n)
    iv = bootstrap_ci(x, n_resamples=4000, seed=0)
    half = 1.96 * x.std(ddof=1) / math.sqrt(n)
    assert iv.estimate == pytest.approx(x.mean())
    assert iv.low == pytest.approx(x.mean() - half, abs=0.1 * half)
    assert iv.high == pytest.approx(x.mean() + half, abs=0.1 * half)


def test_seeded_and_deterministic():
    x = np.arange(10.0)
    a = bootstrap_ci(x, seed=7, n_resamples=2000)
    b = bootstrap_ci(x, seed=7, n_resamples=2000)
    c = bootstrap_ci(x, seed=8, n_resamples=2000)
    assert a == b
    assert (a.low, a.high) != (c.low, c.high)
    assert a.low < a.estimate < a.high


def test_empty_and_nan_values():
    iv = bootstrap_ci([])
    assert iv.n == 0 and math.isnan(iv.estimate) and math.isnan(iv.low)
    iv = bootstrap_ci([1.0, float("nan"), 1.0])
    assert iv.n == 2 and iv.width == 0.0


def test_confidence_widens_interval():
    x = np.random.default_rng(0).normal(size=50)
    narrow = bootstrap_ci(x, confidence=0.5)
    wide = bootstrap_ci(x, confidence=0.99)
    assert wide.low < narrow.low and wide.high > narrow.high
    with pytest.raises(ValueError):
        bootstrap_ci(x, confidence=1.5)


def test_paired_difference_of_a_constant_shift_is_exact():
    b = np.array([0.1, 0.5, 0.3, 0.9])
    iv = paired_difference_ci(b + 0.25, b, seed=3)
    assert iv.estimate == pytest.approx(0.25)
    assert iv.low == pytest.approx(0.25) and iv.high == pytest.approx(0.25)
    assert iv.excludes_zero()
    with pytest.raises(ValueError):
        paired_difference_ci([1, 2], [1, 2, 3])


def test_unpaired_difference_matches_normal_theory():
    rng = np.random.default_rng(1)
    a, b = rng.normal(3.0, 1.0, 3000), rng.normal(1.0, 2.0, 2000)
    iv = unpaired_difference_ci(a, b, n_resamples=3000, seed=0)
    half = 1.96 * math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
    d = a.mean() - b.mean()
    assert iv.estimate == pytest.approx(d)
    assert iv.low == pytest.approx(d - half, abs=0.1 * half)
    assert iv.high == pytest.approx(d + half, abs=0.1 * half)
