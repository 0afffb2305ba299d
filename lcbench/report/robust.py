"""The RL evaluation literature's statistics (Agarwal et al., NeurIPS 2021, "Deep RL at the
edge of the statistical precipice"): interquartile mean, stratified bootstrap intervals and the
probability of improvement.

The resampling is scipy.stats.bootstrap's (rliable 1.2.0, the library of that paper, does not
import with today's `arch` and pandas). Each sample scipy is handed is one stratum and is
resampled on its own, which is what a stratified bootstrap is: the strata keep their sizes in
every resample. Intervals are percentile intervals from a generator seeded by the caller, so the
same store gives the same report.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from scipy import stats

from lcbench.report.bootstrap import NO_INTERVAL, Interval


def iqm(values, axis: int = -1):
    """Interquartile mean: the mean of the middle 50% (scipy's 25% trimmed mean, as rliable)."""
    return stats.trim_mean(values, 0.25, axis=axis)


def _interval(data: tuple, statistic: Callable, estimate: float, n: int, boot: dict) -> Interval:
    """scipy's percentile bootstrap of `statistic` over `data` (one stratum per sample)."""
    result = stats.bootstrap(
        data,
        statistic,
        n_resamples=boot["n_resamples"],
        confidence_level=boot["confidence"],
        method="percentile",
        vectorized=True,
        axis=-1,
        rng=np.random.default_rng(boot["seed"]),
    )
    low, high = result.confidence_interval
    # float noise must not put the estimate a hair outside a degenerate interval
    return Interval(estimate, float(min(low, estimate)), float(max(high, estimate)), n)


def _boot(confidence: float = 0.95, n_resamples: int = 10_000, seed: int = 0) -> dict:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if n_resamples < 1:
        raise ValueError(f"n_resamples must be positive, got {n_resamples}")
    return {"confidence": confidence, "n_resamples": n_resamples, "seed": seed}


def _finite(values) -> np.ndarray:
    arr = np.asarray(values, dtype=float).ravel()
    return arr[np.isfinite(arr)]


def iqm_over_runs(scores: Sequence[float] | np.ndarray, **boot) -> Interval:
    """IQM of the runs' scores and its bootstrap interval over runs (the one stratum of a
    single task). One run gives a zero-width interval, none gives NaNs with n=0."""
    boot = _boot(**boot)
    arr = _finite(scores)
    if arr.size == 0:
        return NO_INTERVAL
    estimate = float(iqm(arr))
    if arr.size < 2:
        return Interval(estimate, estimate, estimate, 1)
    return _interval((arr,), iqm, estimate, int(arr.size), boot)


def iqm_over_episodes(
    runs: Sequence[np.ndarray], score: Callable[[np.ndarray], np.ndarray], **boot
) -> Interval:
    """IQM over runs of each run's score, with an interval from resampling every run's episodes
    within that run (runs as strata): how sure the IQM is given the test laps each run drove.

    `runs[r]` is run r's episodes as an array (inputs, episodes); `score(array)` reduces the
    last axis (episodes) to the run's score, for a resampled array of shape (inputs, ..., k)
    too. A run with fewer than two episodes cannot be resampled: then NaN bounds."""
    boot = _boot(**boot)
    runs = [np.atleast_2d(np.asarray(r, dtype=float)) for r in runs]
    runs = [r for r in runs if r.shape[-1] > 0]
    if not runs:
        return NO_INTERVAL
    estimate = float(iqm(np.array([score(r) for r in runs])))
    if any(r.shape[-1] < 2 for r in runs):
        return Interval(estimate, float("nan"), float("nan"), len(runs))

    def statistic(*samples, axis=-1):
        return iqm(np.stack([score(s) for s in samples], axis=-1))

    return _interval(tuple(runs), statistic, estimate, len(runs), boot)


def _poi(x, y, axis=-1):
    """P(X > Y) + P(X = Y) / 2 over every pair of a run of X and a run of Y (vectorised over
    leading axes)."""
    x = np.moveaxis(np.asarray(x), axis, -1)[..., :, None]
    y = np.moveaxis(np.asarray(y), axis, -1)[..., None, :]
    return (x > y).mean(axis=(-2, -1)) + 0.5 * (x == y).mean(axis=(-2, -1))


def probability_of_improvement(x, y, sign: int = +1) -> float:
    """P(X improves on Y): a run of X scores higher than one of Y (`sign` -1: lower), ties
    counting half; over all pairs of runs, as Agarwal et al. (the Mann-Whitney U over nm)."""
    x, y = _finite(x) * sign, _finite(y) * sign
    if x.size == 0 or y.size == 0:
        return float("nan")
    return float(_poi(x, y))


def poi_interval(x, y, sign: int = +1, **boot) -> Interval:
    """The probability of improvement with its stratified bootstrap interval: the runs of X and
    those of Y are resampled each on their own (the two methods are the strata). `n` is the
    smaller number of runs; with one run on a side the interval has zero width."""
    boot = _boot(**boot)
    x, y = _finite(x) * sign, _finite(y) * sign
    if x.size == 0 or y.size == 0:
        return NO_INTERVAL
    estimate = float(_poi(x, y))
    n = int(min(x.size, y.size))
    if n < 2:
        return Interval(estimate, estimate, estimate, n)
    return _interval((x, y), _poi, estimate, n, boot)
