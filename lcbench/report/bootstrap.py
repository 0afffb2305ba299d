"""Percentile bootstrap intervals over a handful of seeds.

Kept separate and small so it can be checked against data with a known answer; every interval
is seeded, so the same report is written twice from the same store.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

# Resample in chunks so a large sample times many resamples stays within a few tens of MB.
_CHUNK_ELEMENTS = 2_000_000


@dataclass(frozen=True)
class Interval:
    """A point estimate with its bootstrap interval; `n` is the sample size behind it."""

    estimate: float
    low: float
    high: float
    n: int

    @property
    def width(self) -> float:
        return self.high - self.low

    def excludes_zero(self) -> bool:
        return self.n > 0 and (self.low > 0 or self.high < 0)


NO_INTERVAL = Interval(np.nan, np.nan, np.nan, 0)  # the interval of an empty sample


def _clean(values: Sequence[float] | np.ndarray) -> np.ndarray:
    arr = np.asarray(values, dtype=float).ravel()
    return arr[np.isfinite(arr)]


def _resampled_stats(
    arr: np.ndarray, n_resamples: int, rng: np.random.Generator, statistic: Callable
) -> np.ndarray:
    n = arr.shape[0]
    # The chunk size changes no draw (tests/test_report_bootstrap.py), so mutating its bounds
    # gives equivalent mutants.
    per_chunk = max(1, _CHUNK_ELEMENTS // max(n, 1))  # pragma: no mutate
    out = np.empty(n_resamples)
    done = 0
    while done < n_resamples:
        k = min(per_chunk, n_resamples - done)
        idx = rng.integers(0, n, size=(k, n))  # pragma: no mutate (low=0 is the default)
        out[done : done + k] = statistic(arr[idx], axis=1)
        done += k
    return out


def bootstrap_ci(
    values: Sequence[float] | np.ndarray,
    *,
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    seed: int = 0,
    statistic: Callable = np.mean,
) -> Interval:
    """Percentile bootstrap interval of `statistic` (vectorised: takes `axis=`).

    NaNs are dropped. An empty sample gives NaNs with n=0; a single value gives a zero-width
    interval, which the report prints together with n so nobody mistakes it for certainty.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if n_resamples < 1:
        raise ValueError(f"n_resamples must be positive, got {n_resamples}")
    arr = _clean(values)
    if arr.size == 0:
        return NO_INTERVAL
    estimate = float(statistic(arr, axis=0))  # pragma: no mutate (1-D: axis=None is the same)
    rng = np.random.default_rng(seed)
    stats = _resampled_stats(arr, n_resamples, rng, statistic)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(stats, [alpha, 1.0 - alpha])
    # Guard against float noise putting the estimate a hair outside a degenerate interval.
    return Interval(estimate, float(min(low, estimate)), float(max(high, estimate)), int(arr.size))


def range_only_sizes(confidence: float) -> int:
    """The largest sample size whose percentile interval is the sample's range: below it a
    resample of n values draws only the smallest with chance n**-n, more than the interval's
    tail (1 - confidence) / 2, so "the interval excludes 0" says only that every value agrees."""
    tail = (1.0 - confidence) / 2.0
    n = 1
    while (n + 1) ** -(n + 1) > tail:
        n += 1
    return n


def paired_difference_ci(
    a: Sequence[float] | np.ndarray,
    b: Sequence[float] | np.ndarray,
    **kwargs,
) -> Interval:
    """Interval of mean(a - b) resampling pairs (same seed under both methods)."""
    a_arr = np.asarray(a, dtype=float).ravel()
    b_arr = np.asarray(b, dtype=float).ravel()
    if a_arr.shape != b_arr.shape:
        raise ValueError(f"paired samples differ in length: {a_arr.size} vs {b_arr.size}")
    return bootstrap_ci(a_arr - b_arr, **kwargs)


def unpaired_difference_ci(
    a: Sequence[float] | np.ndarray,
    b: Sequence[float] | np.ndarray,
    *,
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    seed: int = 0,
) -> Interval:
    """Interval of mean(a) - mean(b) resampling each group on its own (no shared seeds)."""
    a_arr, b_arr = _clean(a), _clean(b)
    n = int(min(a_arr.size, b_arr.size))
    if n == 0:
        return NO_INTERVAL
    rng = np.random.default_rng(seed)
    sa = _resampled_stats(a_arr, n_resamples, rng, np.mean)
    sb = _resampled_stats(b_arr, n_resamples, rng, np.mean)
    diff = sa - sb
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(diff, [alpha, 1.0 - alpha])
    estimate = float(a_arr.mean() - b_arr.mean())
    return Interval(estimate, float(min(low, estimate)), float(max(high, estimate)), n)
