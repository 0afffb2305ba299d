"""Agarwal et al.'s statistics (lcbench.report.robust) on data with a known answer: the IQM of
known arrays, the probability of improvement counted pair by pair, intervals that contain the
truth on simple data, and the same interval from the same seed."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.stats import norm

from lcbench.report.robust import (
    iqm,
    iqm_over_episodes,
    iqm_over_runs,
    poi_interval,
    probability_of_improvement,
)

BOOT = {"n_resamples": 2000, "seed": 0}


def mean_of_episodes(a):
    return a[0].mean(axis=-1)


@pytest.mark.parametrize(
    ("values", "expected"),
    [
        ([1, 2, 3, 4, 5, 6, 7, 8], (3 + 4 + 5 + 6) / 4),  # the lowest and highest two dropped
        ([1, 2, 3, 4, 100, 200, 300, 400], (3 + 4 + 100 + 200) / 4),
        ([5, 1, 4, 2, 3], (2 + 3 + 4) / 3),  # 5 runs: one dropped at each end, in sorted order
        ([1000, 0, 1, 2], (1 + 2) / 2),  # an outlier run moves the IQM not at all
        ([7, 7, 7], 7.0),
    ],
)
def test_iqm_of_known_arrays(values, expected):
    assert iqm(np.array(values, dtype=float)) == pytest.approx(expected)
    assert iqm_over_runs(values, **BOOT).estimate == pytest.approx(expected)


def _poi_by_hand(x, y):
    """P(X > Y) + P(X = Y) / 2 averaged over every pair, counted one pair at a time."""
    pairs = list(itertools.product(x, y))
    return sum(1.0 if a > b else 0.5 if a == b else 0.0 for a, b in pairs) / len(pairs)


@pytest.mark.parametrize(
    ("x", "y"),
    [
        ([1, 2, 3], [2, 2, 0]),  # 5 wins and 2 ties in 9 pairs: 6/9
        ([1.0], [1.0]),
        ([0.9, 1.0, 1.0, 1.0, 1.0], [0.8, 0.9, 0.9, 1.0, 0.7]),
        ([10, 20], [30, 40, 50]),
    ],
)
def test_probability_of_improvement_counts_pairs(x, y):
    assert probability_of_improvement(x, y) == pytest.approx(_poi_by_hand(x, y))
    # lower is better: the pairs counted the other way round
    assert probability_of_improvement(x, y, sign=-1) == pytest.approx(_poi_by_hand(y, x))
    assert poi_interval(x, y, **BOOT).estimate == pytest.approx(_poi_by_hand(x, y))


def test_probability_of_improvement_by_hand_value():
    assert probability_of_improvement([1, 2, 3], [2, 2, 0]) == pytest.approx(6 / 9)
    assert probability_of_improvement([1, 1], [0, 0]) == 1.0
    assert poi_interval([1, 1], [0, 0], **BOOT) == poi_interval([1, 1], [0, 0], **BOOT)
    iv = poi_interval([1, 1, 1], [0, 0, 0], **BOOT)
    assert (iv.estimate, iv.low, iv.high) == (1.0, 1.0, 1.0)  # every resample: 1


def test_intervals_contain_the_truth_on_simple_data():
    rng = np.random.default_rng(1)
    # N(3, 1): the IQM of the distribution is its mean, 3
    iv = iqm_over_runs(rng.normal(3.0, 1.0, 400), **BOOT)
    assert iv.low < 3.0 < iv.high and iv.width < 0.4
    # X ~ N(1, 1), Y ~ N(0, 1): P(X > Y) = Phi(1 / sqrt 2)
    truth = norm.cdf(1 / math.sqrt(2))
    iv = poi_interval(rng.normal(1.0, 1.0, 300), rng.normal(0.0, 1.0, 300), **BOOT)
    assert iv.low < truth < iv.high and iv.width < 0.15
    # 8 runs of 200 episodes each, run r's episodes N(r, 1): the IQM of the run means is that
    # of 0..7, 3.5, and resampling episodes within runs leaves the run means close to r
    runs = [rng.normal(r, 1.0, (1, 200)) for r in range(8)]
    iv = iqm_over_episodes(runs, mean_of_episodes, **BOOT)
    assert iv.low < 3.5 < iv.high and iv.width < 0.3


def test_episode_resampling_keeps_each_run_in_its_stratum():
    # every episode of a run alike: resampling episodes within runs cannot move the runs'
    # scores, so the interval has zero width however different the runs are
    runs = [np.full((1, 10), float(r)) for r in (0, 10, 20, 30)]
    iv = iqm_over_episodes(runs, mean_of_episodes, **BOOT)
    assert (iv.estimate, iv.low, iv.high, iv.n) == (15.0, 15.0, 15.0, 4)
    # resampling the runs instead moves the IQM of the same four scores
    iv = iqm_over_runs([0, 10, 20, 30], **BOOT)
    assert iv.low < 15.0 < iv.high


def test_a_score_of_several_inputs_resamples_them_together():
    # collisions and metres of one episode stay together: every episode is 1 collision in
    # 1000 m, so every resample of a run gives 1 per 1000 m exactly
    def per_km(a):
        return a[0].sum(axis=-1) / a[1].sum(axis=-1) * 1000

    runs = [np.array([[1.0, 2.0, 3.0], [1000.0, 2000.0, 3000.0]]) for _ in range(3)]
    iv = iqm_over_episodes(runs, per_km, **BOOT)
    assert iv.estimate == pytest.approx(1.0)
    assert iv.low == pytest.approx(1.0) and iv.high == pytest.approx(1.0)


def test_seeded_and_deterministic():
    values = np.random.default_rng(2).normal(0, 1, 30)
    runs = [np.random.default_rng(r).normal(0, 1, (1, 10)) for r in range(5)]
    for compute in (
        lambda seed: iqm_over_runs(values, n_resamples=500, seed=seed),
        lambda seed: poi_interval(values[:15], values[15:], n_resamples=500, seed=seed),
        lambda seed: iqm_over_episodes(runs, mean_of_episodes, n_resamples=500, seed=seed),
    ):
        assert compute(0) == compute(0)
        assert compute(0) != compute(1)


def test_small_and_empty_samples():
    assert iqm_over_runs([], **BOOT).n == 0 and math.isnan(iqm_over_runs([], **BOOT).estimate)
    one = iqm_over_runs([4.0], **BOOT)
    assert (one.estimate, one.low, one.high, one.n) == (4.0, 4.0, 4.0, 1)
    assert iqm_over_runs([1.0, float("nan"), 3.0], **BOOT).n == 2
    assert poi_interval([1.0], [], **BOOT).n == 0
    single = poi_interval([2.0], [1.0, 3.0], **BOOT)
    assert (single.estimate, single.low, single.high, single.n) == (0.5, 0.5, 0.5, 1)
    lone_episode = iqm_over_episodes([np.ones((1, 1)), np.ones((1, 5))], mean_of_episodes)
    assert lone_episode.estimate == 1.0 and math.isnan(lone_episode.low)
    assert iqm_over_episodes([], mean_of_episodes).n == 0
    with pytest.raises(ValueError, match="confidence"):
        iqm_over_runs([1.0, 2.0], confidence=1.0)
