"""dmm_rl.comparison.stats against hand-computed values: IQM, (stratified) bootstrap intervals, probability of
improvement, censored steps-to-solve, area under the curve, failure counts; bad input rejected."""

from __future__ import annotations

import numpy as np
import pytest

from dmm_rl.comparison.stats import (
    area_under_curve,
    bootstrap_ci,
    counts_on_grid,
    interval_estimate,
    iqm,
    probability_of_improvement,
    step_curve,
    steps_to_solve,
    steps_until_stays_solved,
)

FAST = {"resamples": 2000}


# ---------------------------------------------------------------------------------------------- IQM


@pytest.mark.parametrize(
    ("values", "expected"),
    [
        ([7.0], 7.0),  # n < 4: nothing trimmed
        ([1, 2, 10], 13 / 3),
        ([4, 1, 3, 2], 2.5),  # trims 1 each end: mean(2, 3)
        ([1, 2, 3, 4, 100], 3.0),  # floor(5/4) = 1: mean(2, 3, 4)
        ([8, 1, 7, 2, 6, 3, 5, 4], 4.5),  # trims 2 each end: mean(3, 4, 5, 6)
        ([0, 0, 1, 2, 3, 4, 1000, -1000], 1.5),  # mean(0, 1, 2, 3)
        (np.arange(10.0), 4.5),  # floor(10/4) = 2: mean(2..7)
    ],
)
def test_iqm_hand_computed(values, expected):
    assert iqm(values) == pytest.approx(expected, rel=1e-12)


def test_iqm_matches_scipy_trim_mean():
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(1)
    for n in range(1, 30):
        x = rng.normal(size=n) * 100
        assert iqm(x) == pytest.approx(scipy_stats.trim_mean(x, 0.25), rel=1e-12, abs=1e-12)


# ---------------------------------------------------------------------------------------------- bootstrap


def test_bootstrap_of_a_constant_is_the_constant():
    for stat in ("iqm", "mean", "median", np.max):
        assert bootstrap_ci([2.5] * 7, stat, **FAST) == (2.5, 2.5)


def test_stratified_bootstrap_keeps_each_stratum_size():
    # every resample of the strata [0, 0, 0] and [10] is again three 0s and one 10: mean 2.5, always
    assert bootstrap_ci([[0, 0, 0], [10]], "mean", **FAST) == (2.5, 2.5)
    # pooled as one stratum, resamples may hold zero to four 10s: 0.0 and 10.0 are both inside the 99% range
    low, high = bootstrap_ci([0, 0, 0, 10], "mean", level=0.99, **FAST)
    assert low == 0.0 and high >= 7.5
    # a callable sees the concatenation, of the full size, stratum by stratum
    seen = set()

    def stat(a):
        seen.add((a.size, tuple(a[:3]), a[3] in (10, 20)))
        return float(a.sum())

    bootstrap_ci([[0, 0, 0], [10, 20]], stat, resamples=50)
    assert seen and all(size == 5 and head == (0, 0, 0) and tail for size, head, tail in seen)


def test_bootstrap_quantiles_of_a_two_point_sample():
    # the mean of a resample of [0, 1] is 0, 0.5 or 1 with probabilities 1/4, 1/2, 1/4
    assert bootstrap_ci([0, 1], "mean") == (0.0, 1.0)  # the 2.5% and 97.5% quantiles
    assert bootstrap_ci([0, 1], "mean", level=0.4) == (0.5, 0.5)  # the 30% and 70% quantiles


def test_bootstrap_is_reproducible_and_seeded():
    x = np.random.default_rng(3).normal(size=12)
    a = bootstrap_ci(x, "iqm", seed=5, **FAST)
    assert a == bootstrap_ci(list(x), "iqm", seed=5, **FAST)
    assert a != bootstrap_ci(x, "iqm", seed=6, **FAST)
    assert a[0] < iqm(x) < a[1]
    # a wider level gives a wider interval from the same resamples
    b = bootstrap_ci(x, "iqm", level=0.5, seed=5, **FAST)
    assert a[0] <= b[0] <= b[1] <= a[1]


def test_named_and_callable_statistics_see_the_same_resamples():
    x = np.random.default_rng(4).normal(size=9)
    named = bootstrap_ci(x, "median", resamples=300)
    assert named == pytest.approx(bootstrap_ci(x, np.median, resamples=300), rel=1e-12)
    assert bootstrap_ci(x, "iqm", resamples=300) == pytest.approx(
        bootstrap_ci(x, iqm, resamples=300), rel=1e-12
    )


def test_interval_estimate():
    est = interval_estimate([[1, 2, 3, 4], [10, 20, 30, 40]], "mean", **FAST)
    assert set(est) == {"point", "low", "high"}
    assert est["point"] == 13.75
    assert est["low"] < est["point"] < est["high"]
    est = interval_estimate([4, 1, 3, 2], **FAST)  # iqm by default
    assert est["point"] == 2.5
    assert interval_estimate([3.0, 3.0], "median", **FAST) == {"point": 3.0, "low": 3.0, "high": 3.0}
    assert interval_estimate([1, 5, 9], lambda a: a.max() - a.min(), **FAST)["point"] == 8.0


# ---------------------------------------------------------------------------------------------- P(X > Y)


def test_probability_of_improvement_hand_computed():
    # x=[1,2,3], y=[2,2,2]: pairs 1<2 (x3: 0), 2=2 (x3: 0.5 each), 3>2 (x3: 1 each): (0 + 1.5 + 3) / 9
    assert probability_of_improvement([1, 2, 3], [2, 2, 2], **FAST)["point"] == 0.5
    # x=[1,2,3,4], y=[2,2]: 1 -> 0, 2 -> 0.5 + 0.5, 3 -> 2, 4 -> 2: 5 / 8
    assert probability_of_improvement([1, 2, 3, 4], [2, 2], **FAST)["point"] == 0.625
    assert probability_of_improvement([2, 2], [1, 2, 3, 4], **FAST)["point"] == 0.375
    # lower is better: 1 -> 2, 2 -> 0.5 + 0.5, 3 -> 0, 4 -> 0: 3 / 8
    lower = probability_of_improvement([1, 2, 3, 4], [2, 2], higher_is_better=False, **FAST)
    assert lower["point"] == 0.375
    # strata: the average of the per-stratum probabilities, (1 + 0.625) / 2
    strat = probability_of_improvement([[5, 6], [1, 2, 3, 4]], [[0], [2, 2]], **FAST)
    assert strat["point"] == pytest.approx(0.8125)


def test_probability_of_improvement_intervals():
    assert probability_of_improvement([3, 3], [1, 1], **FAST) == {"point": 1.0, "low": 1.0, "high": 1.0}
    assert probability_of_improvement([1, 2], [5, 7, 9], **FAST) == {"point": 0.0, "low": 0.0, "high": 0.0}
    x = np.random.default_rng(7).normal(1.0, 1.0, size=10)
    y = np.random.default_rng(8).normal(0.0, 1.0, size=10)
    p = probability_of_improvement(x, y, seed=2, **FAST)
    assert 0 <= p["low"] < p["point"] < p["high"] <= 1
    assert p == probability_of_improvement(x, y, seed=2, **FAST)
    # swapping the two, or flipping the direction, mirrors the point around 0.5
    assert probability_of_improvement(y, x, **FAST)["point"] == pytest.approx(1 - p["point"])
    flipped = probability_of_improvement(x, y, higher_is_better=False, **FAST)
    assert flipped["point"] == pytest.approx(1 - p["point"])


def test_probability_of_improvement_matches_mann_whitney():
    scipy_stats = pytest.importorskip("scipy.stats")
    x, y = [1, 2, 2, 3, 5, 8], [2, 3, 3, 4]
    u = scipy_stats.mannwhitneyu(x, y, alternative="two-sided").statistic
    assert probability_of_improvement(x, y, resamples=1)["point"] == pytest.approx(u / (len(x) * len(y)))


# ---------------------------------------------------------------------------------------------- runs

DIP = [(2000, 500.0), (4000, 100.0), (6000, 500.0), (8000, 500.0)]


def test_steps_to_solve():
    assert steps_to_solve(DIP, 475, 10_000) == (2000, True)
    assert steps_to_solve([(1000, 10.0), (2000, 475.0)], 475, 10_000) == (2000, True)  # >= threshold
    assert steps_to_solve([(1000, 10.0), (2000, 474.9)], 475, 10_000) == (10_000, False)  # censored
    assert steps_to_solve([], 475, 10_000) == (10_000, False)
    # evals past the budget do not count
    assert steps_to_solve([(1000, 10.0), (12_000, 500.0)], 475, 10_000) == (10_000, False)


def test_steps_until_stays_solved():
    assert steps_until_stays_solved(DIP, 475, 10_000) == (6000, True)
    assert steps_until_stays_solved(DIP[:1] + DIP[2:], 475, 10_000) == (2000, True)
    assert steps_until_stays_solved(DIP[:2], 475, 10_000) == (10_000, False)  # last eval below
    assert steps_until_stays_solved([], 475, 10_000) == (10_000, False)
    assert steps_until_stays_solved(DIP + [(12_000, 0.0)], 475, 10_000) == (6000, True)  # past the budget
    assert steps_until_stays_solved(DIP, 475, 5000) == (5000, False)


def test_area_under_curve():
    # 0 on [0, 2000), 500 on [2000, 4000), 100 on [4000, 6000), 500 on [6000, 10000]:
    # (0 + 500*2000 + 100*2000 + 500*4000) / 10000 = 320
    assert area_under_curve(DIP, 10_000) == pytest.approx(320.0)
    assert area_under_curve(DIP, 10_000, normalise_by=500) == pytest.approx(0.64)
    assert area_under_curve(DIP, 10_000, initial=50.0) == pytest.approx(330.0)
    assert area_under_curve(DIP, 5000) == pytest.approx((500 * 2000 + 100 * 1000) / 5000)
    assert area_under_curve([], 100, initial=3.0) == 3.0
    assert area_under_curve([(0, 7.0)], 100) == 7.0
    # training episodes (frames at the end, return) the same way: 0 until 20, 20 until 50, 30 until 100
    assert area_under_curve([(20, 20.0), (50, 30.0)], 100) == pytest.approx((20 * 30 + 30 * 50) / 100)


def test_mean_bootstrap_ci_of_the_summary_tables():
    """The "mean (low-high)" of compare's summary tables is stats.bootstrap_ci(values, "mean")."""
    low, high = bootstrap_ci([10.0, 10.0, 10.0], "mean")
    assert low == high == 10.0
    low, high = bootstrap_ci([0.0, 10.0, 20.0, 30.0], "mean")
    assert 0.0 < low < 15.0 < high < 30.0
    assert bootstrap_ci([0.0, 10.0, 20.0, 30.0], "mean") == (low, high)  # seeded: tables reproduce


def test_step_curve_is_the_curve_area_under_curve_integrates():
    points = [(20, 20.0), (50, 30.0), (50, 35.0)]  # two episodes ending in the same batch: the last holds
    assert step_curve(points, [0, 19, 20, 49, 50, 100]).tolist() == [0, 0, 20, 20, 35, 35]
    assert np.isnan(step_curve(points, [10], initial=float("nan"))).all()
    assert step_curve([], [0, 5], initial=2.0).tolist() == [2.0, 2.0]
    grid = np.arange(100)  # its mean over the frames is area_under_curve's value
    assert step_curve(points, grid).mean() == pytest.approx(area_under_curve(points, 100))


def test_counts_on_grid():
    counts = counts_on_grid([30, 10, 10, 50], [0, 10, 20, 50, 100])
    assert counts.tolist() == [0, 2, 2, 4, 4]
    assert counts.dtype == np.int64
    assert counts_on_grid([], [0, 5]).tolist() == [0, 0]


# ---------------------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "call",
    [
        lambda: iqm([]),
        lambda: iqm([1.0, float("nan")]),
        lambda: iqm([1.0, float("inf")]),
        lambda: iqm([[1.0, 2.0]]),
        lambda: bootstrap_ci([], "mean"),
        lambda: bootstrap_ci([[1.0], []], "mean"),
        lambda: bootstrap_ci([[1.0], 2.0], "mean"),
        lambda: bootstrap_ci(np.ones((3, 2)), "mean"),
        lambda: bootstrap_ci([1.0, 2.0], "mode"),
        lambda: bootstrap_ci([1.0, 2.0], "mean", level=1.0),
        lambda: bootstrap_ci([1.0, 2.0], "mean", level=0.0),
        lambda: bootstrap_ci([1.0, 2.0], "mean", resamples=0),
        lambda: bootstrap_ci([1.0, 2.0], lambda a: float("nan"), resamples=5),
        lambda: interval_estimate([float("nan")]),
        lambda: probability_of_improvement([1.0], []),
        lambda: probability_of_improvement([[1.0], [2.0]], [[1.0]]),
        lambda: probability_of_improvement([1.0], [2.0], level=2),
        lambda: steps_to_solve([(1000, float("nan"))], 475, 10_000),
        lambda: steps_to_solve([(2000, 1.0), (1000, 1.0)], 475, 10_000),
        lambda: steps_to_solve(DIP, float("nan"), 10_000),
        lambda: steps_until_stays_solved(DIP, 475, 0),
        lambda: area_under_curve(DIP, -1),
        lambda: area_under_curve(DIP, 100, normalise_by=0),
        lambda: area_under_curve([(1, 2, 3)], 100),
        lambda: counts_on_grid([float("nan")], [1.0]),
        lambda: counts_on_grid([1.0], []),
        lambda: step_curve([(10, 1.0), (5, 1.0)], [1.0]),
        lambda: step_curve([(10, 1.0)], [float("inf")]),
    ],
)
def test_bad_input_is_a_value_error(call):
    with pytest.raises(ValueError):
        call()
