"""The bootstrap intervals on data whose answer is known."""

import math

import numpy as np
import pytest

from lcbench.report import bootstrap
from lcbench.report.bootstrap import (
    Interval,
    bootstrap_ci,
    paired_difference_ci,
    unpaired_difference_ci,
)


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


# --------------------------------------------------------------------------- by hand
def hand_means(values, n_resamples: int, rng: np.random.Generator) -> list[float]:
    """n_resamples resamples of `values` with replacement, one at a time, and their means."""
    values = np.asarray(values, dtype=float)
    n = len(values)
    return [float(values[rng.integers(0, n, size=n)].mean()) for _ in range(n_resamples)]


def hand_interval(stats, confidence: float) -> tuple[float, float]:
    """The percentile interval: the (1 - confidence)/2 and (1 + confidence)/2 quantiles."""
    low, high = np.quantile(stats, [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(low), float(high)


def assert_interval(iv, estimate: float, low: float, high: float, n: int) -> None:
    assert (iv.estimate, iv.low, iv.high, iv.n) == (
        pytest.approx(estimate, rel=1e-12),
        pytest.approx(low, rel=1e-12),
        pytest.approx(high, rel=1e-12),
        n,
    )


SAMPLE = [0.3, 1.9, 0.7, 2.6, 1.1, 0.2, 3.4]  # mean 10.2 / 7
OTHER = [1.5, 0.4, 2.2, 0.9, 1.6]  # mean 6.6 / 5


def test_bootstrap_ci_is_a_hand_percentile_bootstrap_with_its_defaults():
    # Defaults: 10,000 resamples from default_rng(0), 95 %: the 2.5 % and 97.5 % quantiles.
    low, high = hand_interval(hand_means(SAMPLE, 10_000, np.random.default_rng(0)), 0.95)
    iv = bootstrap_ci(SAMPLE)
    assert_interval(iv, 10.2 / 7, low, high, 7)
    assert low < 10.2 / 7 < high


def test_paired_difference_ci_is_a_hand_bootstrap_of_the_differences_with_its_arguments():
    differences = [0.5, -0.2, 0.9, 0.1, 0.4, -0.3, 0.6]  # mean 2.0 / 7
    a = [s + d for s, d in zip(SAMPLE, differences, strict=True)]
    means = hand_means(differences, 300, np.random.default_rng(5))
    low, high = hand_interval(means, 0.8)
    iv = paired_difference_ci(a, SAMPLE, seed=5, n_resamples=300, confidence=0.8)
    assert_interval(iv, 2.0 / 7, low, high, 7)


def test_paired_difference_ci_of_yes_no_outcomes_given_as_booleans():
    # Per-seed yes/no outcomes (collision-free or not) as booleans: the same interval as 1.0 / 0.0.
    a = [True, True, False, True, True]
    b = [False, True, False, False, True]
    iv = paired_difference_ci(a, b, seed=2, n_resamples=400)
    low, high = hand_interval(hand_means([1, 0, 0, 1, 0], 400, np.random.default_rng(2)), 0.95)
    assert_interval(iv, 0.4, low, high, 5)


def test_paired_samples_of_different_lengths_are_refused_with_both_lengths():
    with pytest.raises(ValueError, match=r"^paired samples differ in length: 2 vs 3$"):
        paired_difference_ci([1, 2], [1, 2, 3])


def test_unpaired_difference_ci_is_a_hand_bootstrap_with_its_defaults():
    # One default_rng(0): 10,000 resamples of a first, then 10,000 of b; the interval of the
    # differences of their means, pair by pair; n is the smaller group.
    rng = np.random.default_rng(0)
    means_a, means_b = hand_means(SAMPLE, 10_000, rng), hand_means(OTHER, 10_000, rng)
    low, high = hand_interval(np.subtract(means_a, means_b), 0.95)
    iv = unpaired_difference_ci(SAMPLE, OTHER)
    assert_interval(iv, 10.2 / 7 - 6.6 / 5, low, high, 5)


def test_unpaired_difference_ci_with_its_arguments_and_a_group_of_one():
    rng = np.random.default_rng(9)
    means_a, means_b = hand_means([2.0], 250, rng), hand_means(OTHER, 250, rng)
    low, high = hand_interval(np.subtract(means_a, means_b), 0.5)
    iv = unpaired_difference_ci([2.0, float("nan")], OTHER, seed=9, n_resamples=250, confidence=0.5)
    assert_interval(iv, 2.0 - 6.6 / 5, low, high, 1)


def test_unpaired_difference_ci_of_an_empty_group_is_all_nan():
    for a, b in (([], OTHER), (SAMPLE, [float("nan")])):
        iv = unpaired_difference_ci(a, b)
        assert iv.n == 0 and all(math.isnan(x) for x in (iv.estimate, iv.low, iv.high))


@pytest.mark.parametrize(
    "interval, excludes",
    [
        ((0.5, 0.1, 0.9, 4), True),
        ((-0.5, -0.9, -0.1, 4), True),
        ((0.2, -0.5, 0.5, 4), False),  # straddles zero
        ((0.2, 0.0, 0.5, 4), False),  # touches it from above
        ((-0.2, -0.5, 0.0, 4), False),  # from below
        ((2.0, 2.0, 2.0, 1), True),  # one seed: the zero-width interval at 2 (n says how few)
        ((1.0, 0.5, 1.5, 0), False),  # no sample: never
    ],
)
def test_excludes_zero(interval, excludes):
    assert Interval(*interval).excludes_zero() is excludes


def test_a_missing_value_none_or_nan_is_dropped():
    # A seed without the metric (None, or NaN) is left out: the interval of the other two.
    iv = bootstrap_ci([2.0, None, 4.0, float("nan")], seed=3, n_resamples=200)
    low, high = hand_interval(hand_means([2.0, 4.0], 200, np.random.default_rng(3)), 0.95)
    assert_interval(iv, 3.0, low, high, 2)


def test_a_single_value_is_a_zero_width_interval_with_n_1():
    assert bootstrap_ci([2.5]) == Interval(2.5, 2.5, 2.5, 1)


def test_an_empty_sample_is_all_nan():
    iv = bootstrap_ci([float("nan")])
    assert iv.n == 0 and all(math.isnan(x) for x in (iv.estimate, iv.low, iv.high))


def test_one_resample_is_allowed():
    # The one resample's mean is both quantiles; the interval is widened to hold the estimate.
    (mean,) = hand_means(SAMPLE, 1, np.random.default_rng(4))
    iv = bootstrap_ci(SAMPLE, n_resamples=1, seed=4)
    assert mean != pytest.approx(10.2 / 7)
    assert_interval(iv, 10.2 / 7, min(mean, 10.2 / 7), max(mean, 10.2 / 7), 7)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"confidence": 0.0}, "confidence must be in (0, 1), got 0.0"),
        ({"confidence": 1.0}, "confidence must be in (0, 1), got 1.0"),
        ({"confidence": 1.5}, "confidence must be in (0, 1), got 1.5"),
        ({"n_resamples": 0}, "n_resamples must be positive, got 0"),
    ],
)
def test_bad_arguments_are_refused_with_their_message(kwargs, message):
    with pytest.raises(ValueError) as refused:
        bootstrap_ci(SAMPLE, **kwargs)
    assert str(refused.value) == message


def test_another_statistic_is_called_with_its_axis():
    # A statistic that must be told its axis (the median here): the estimate over the sample,
    # each resample's along its row. The median of SAMPLE is 1.1.
    def median(values, *, axis):
        return np.median(values, axis=axis)

    rng = np.random.default_rng(6)
    medians = [float(np.median(np.asarray(SAMPLE)[rng.integers(0, 7, size=7)])) for _ in range(500)]
    low, high = hand_interval(medians, 0.9)
    iv = bootstrap_ci(SAMPLE, statistic=median, n_resamples=500, seed=6, confidence=0.9)
    assert_interval(iv, 1.1, min(low, 1.1), max(high, 1.1), 7)


@pytest.mark.parametrize("chunk_elements", [1, 7, 20, 10**9])
def test_resampling_in_chunks_draws_the_same_resamples(monkeypatch, chunk_elements):
    # The chunks only bound memory: numpy's Generator draws a (k, n) block as k (1, n) rows in
    # turn, so any chunk size gives the interval of one unchunked draw.
    expected = bootstrap_ci(SAMPLE, n_resamples=50, seed=3)
    monkeypatch.setattr(bootstrap, "_CHUNK_ELEMENTS", chunk_elements)
    assert bootstrap_ci(SAMPLE, n_resamples=50, seed=3) == expected


def test_a_pair_with_a_missing_value_on_either_side_is_dropped():
    # A seed whose metric is missing (None) under one method has no difference: the interval is
    # the one of the remaining pairs' differences.
    a = [1.5, None, 2.0, 0.5, 1.0]
    b = [1.0, 2.0, 1.0, None, 0.75]
    iv = paired_difference_ci(a, b, seed=4, n_resamples=300)
    low, high = hand_interval(hand_means([0.5, 1.0, 0.25], 300, np.random.default_rng(4)), 0.95)
    assert_interval(iv, 1.75 / 3, low, high, 3)


def test_the_default_is_ten_thousand_resamples():
    # A sample whose resampled means are (almost) all distinct, so that one resample more or less
    # moves the interpolated quantiles.
    values = np.sqrt(np.arange(2.0, 22.0))
    low, high = hand_interval(hand_means(values, 10_000, np.random.default_rng(0)), 0.95)
    assert_interval(bootstrap_ci(values), values.mean(), low, high, 20)


@pytest.mark.parametrize(("confidence", "sizes"), [(0.95, 3), (0.9, 2), (0.99, 3), (0.999, 4)])
def test_up_to_range_only_sizes_the_interval_is_the_range_of_the_values(confidence, sizes):
    assert bootstrap.range_only_sizes(confidence) == sizes
    rng = np.random.default_rng(1)
    for n in range(2, sizes + 3):
        values = rng.normal(size=n)
        iv = bootstrap.bootstrap_ci(values, confidence=confidence, n_resamples=20_000)
        is_range = (iv.low, iv.high) == (values.min(), values.max())
        assert is_range == (n <= sizes), n
