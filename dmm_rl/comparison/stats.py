"""Aggregate statistics over seeds, with bootstrap confidence intervals, for comparing agents.

The definitions follow rliable (Agarwal et al. 2021, "Deep Reinforcement Learning at the Edge of the
Statistical Precipice"): the interquartile mean (IQM) as the headline statistic, percentile confidence
intervals from a *stratified* bootstrap (runs resampled with replacement within each task), and the
probability of improvement P(X > Y) from the Mann-Whitney U statistic. They are written here in numpy rather
than imported from rliable (or scipy) to keep the dependency list short, and so that every bootstrap is
vectorised and seeded: the same inputs and ``seed`` always give the same interval.

Steps-to-solve is *censored*: a run that never reaches the threshold within the budget is recorded at the
budget (its true value is larger, maybe infinite). :func:`steps_to_solve` and :func:`steps_until_stays_solved`
return that censored value together with a ``solved`` flag; the number of solved runs must be reported next
to any statistic of censored values. The mean of censored values is a lower bound of the true mean; so are
the IQM and the median, but the IQM of n runs is *exact* while at most ``floor(n / 4)`` of them are censored
(they all fall in the trimmed top quarter), and the median while fewer than half are.

Curves (an eval history or the training episodes, both lists of ``(frames, value)``) are summarised by
:func:`area_under_curve`, the mean value over the training budget, and failure times by
:func:`counts_on_grid`, the cumulative count of failures at each frame of a grid.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

__all__ = [
    "area_under_curve",
    "bootstrap_ci",
    "counts_on_grid",
    "interval_estimate",
    "iqm",
    "probability_of_improvement",
    "step_curve",
    "steps_to_solve",
    "steps_until_stays_solved",
]

Values = Sequence[float] | np.ndarray
"""One sample: a 1-D sequence of finite numbers (e.g. one value per seed)."""
Strata = Values | Sequence[Values]
"""One sample, or a list of samples (one per stratum, e.g. per environment), resampled separately."""
Statistic = str | Callable[[np.ndarray], float]
"""``"iqm"``, ``"mean"``, ``"median"``, or a function of a 1-D array."""

# the bootstrap works in blocks of resamples holding at most this many numbers, to bound its memory
_BLOCK_ELEMENTS = 2_000_000


# ---------------------------------------------------------------------------------------------- checking


def _finite_1d(values: Values, name: str) -> np.ndarray:
    """``values`` as a non-empty 1-D float array of finite numbers, else a ValueError naming ``name``."""
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: expected numbers, got {values!r}.") from e
    if a.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D sequence of numbers, got shape {a.shape}.")
    if a.size == 0:
        raise ValueError(f"{name}: empty; need at least one value.")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or inf: {a.tolist()}.")
    return a


def _strata(values: Strata, name: str) -> list[np.ndarray]:
    """A single sample -> one stratum; a sequence of samples -> one stratum each. 2-D arrays are refused,
    since rliable's score matrices are (runs x tasks) and rows or columns would be a silent guess."""
    if isinstance(values, np.ndarray):
        if values.ndim >= 2:
            raise ValueError(
                f"{name}: a {values.ndim}-D array is ambiguous; pass a list of 1-D arrays, one per stratum "
                "(for an rliable (runs x tasks) matrix m: list(m.T))."
            )
        return [_finite_1d(values, name)]
    try:
        items = list(values)
    except TypeError as e:
        raise ValueError(f"{name}: expected a sequence of numbers or of samples, got {values!r}.") from e
    if not items:
        raise ValueError(f"{name}: empty; need at least one value.")
    dims = {np.ndim(v) for v in items}
    if dims == {0}:
        return [_finite_1d(items, name)]
    if dims == {1}:
        return [_finite_1d(v, f"{name}[{i}]") for i, v in enumerate(items)]
    raise ValueError(f"{name}: mix numbers and samples, or nest deeper than one level of strata.")


def _check_bootstrap(level: float, resamples: int) -> None:
    if not (isinstance(level, (int, float)) and 0 < level < 1):
        raise ValueError(f"level must lie strictly between 0 and 1, got {level!r}.")
    if isinstance(resamples, bool) or not isinstance(resamples, (int, np.integer)) or resamples < 1:
        raise ValueError(f"resamples must be an integer >= 1, got {resamples!r}.")


def _check_number(x: float, name: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a number, got {x!r}.") from e
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {x!r}.")
    return v


def _check_budget(budget: float) -> float:
    b = _check_number(budget, "budget")
    if b <= 0:
        raise ValueError(f"budget must be > 0, got {budget!r}.")
    return b


def _points(points: Sequence[tuple[float, float]], name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(frames, values)`` arrays from a list of pairs; frames >= 0 and non-decreasing, all finite. An empty
    list gives two empty arrays."""
    pts = list(points)
    if not pts:
        return np.empty(0), np.empty(0)
    try:
        a = np.asarray(pts, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: expected (frames, value) pairs, got {pts!r}.") from e
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name}: expected (frames, value) pairs, got shape {a.shape}.")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or inf.")
    frames, vals = a[:, 0], a[:, 1]
    if frames[0] < 0 or np.any(np.diff(frames) < 0):
        raise ValueError(f"{name}: frames must be >= 0 and non-decreasing, got {frames.tolist()}.")
    return frames, vals


# ---------------------------------------------------------------------------------------------- statistics


def iqm(values: Values) -> float:
    """The interquartile mean: the mean of the middle 50% of ``values``, trimming ``floor(n / 4)`` from each
    end (rliable's definition, ``scipy.stats.trim_mean(values, 0.25)``; with fewer than 4 values nothing is
    trimmed). Robust to a few outlying seeds, yet uses half the runs, unlike the median."""
    a = np.sort(_finite_1d(values, "values"))
    k = int(0.25 * a.size)
    return float(np.mean(a[k : a.size - k]))


def _iqm_rows(a: np.ndarray) -> np.ndarray:
    a = np.sort(a, axis=1)
    k = int(0.25 * a.shape[1])
    return np.mean(a[:, k : a.shape[1] - k], axis=1)


_NAMED: dict[str, tuple[Callable[[np.ndarray], float], Callable[[np.ndarray], np.ndarray]]] = {
    # name: (of one 1-D sample, of each row of a 2-D array)
    "iqm": (iqm, _iqm_rows),
    "mean": (lambda a: float(np.mean(a)), lambda a: np.mean(a, axis=1)),
    "median": (lambda a: float(np.median(a)), lambda a: np.median(a, axis=1)),
}


def _statistic(
    statistic: Statistic,
) -> tuple[Callable[[np.ndarray], float], Callable[[np.ndarray], np.ndarray]]:
    """The statistic of one sample and of each row of a block of resamples (vectorised for the named ones)."""
    if isinstance(statistic, str):
        if statistic not in _NAMED:
            raise ValueError(f"statistic must be one of {sorted(_NAMED)} or a callable, got {statistic!r}.")
        return _NAMED[statistic]
    if not callable(statistic):
        raise ValueError(f"statistic must be one of {sorted(_NAMED)} or a callable, got {statistic!r}.")

    def one(a: np.ndarray) -> float:
        return float(statistic(a))

    def rows(a: np.ndarray) -> np.ndarray:
        return np.array([one(row) for row in a], dtype=float)

    return one, rows


def _percentile_ci(dist: np.ndarray, level: float) -> tuple[float, float]:
    if not np.all(np.isfinite(dist)):
        raise ValueError("the statistic gave NaN or inf on some bootstrap resample.")
    low, high = np.percentile(dist, [100 * (1 - level) / 2, 100 * (1 + level) / 2])
    return float(low), float(high)


def _blocks(resamples: int, per_resample: int) -> list[int]:
    """Sizes of the blocks of resamples: a fixed function of the sizes, so results depend only on ``seed``."""
    size = max(1, _BLOCK_ELEMENTS // max(1, per_resample))
    return [min(size, resamples - start) for start in range(0, resamples, size)]


def _resample(rng: np.random.Generator, sample: np.ndarray, count: int) -> np.ndarray:
    """``count`` resamples of ``sample`` with replacement, one per row: shape ``[count, len(sample)]``."""
    return sample[rng.integers(0, sample.size, size=(count, sample.size))]


def bootstrap_ci(
    values: Strata,
    statistic: Statistic = "iqm",
    level: float = 0.95,
    resamples: int = 10_000,
    seed: int = 0,
) -> tuple[float, float]:
    """A percentile-bootstrap confidence interval ``(low, high)`` for ``statistic`` of ``values``.

    ``values`` is one sample, or a list of samples, one per stratum (task / environment). Each stratum is
    resampled with replacement independently, keeping its size, and the statistic is computed on the
    concatenation of the resampled strata: rliable's stratified bootstrap, which keeps every task's weight
    fixed, so the interval reflects the spread over seeds and not which tasks a resample happened to draw.
    The interval holds the ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles of the ``resamples``
    bootstrap values. Named statistics are vectorised; a callable is called once per resample.
    """
    strata = _strata(values, "values")
    _check_bootstrap(level, resamples)
    _, of_rows = _statistic(statistic)
    rng = np.random.default_rng(seed)
    total = sum(s.size for s in strata)
    dist = np.concatenate(
        [
            of_rows(np.concatenate([_resample(rng, s, count) for s in strata], axis=1))
            for count in _blocks(resamples, total)
        ]
    )
    return _percentile_ci(dist, level)


def interval_estimate(
    values: Strata,
    statistic: Statistic = "iqm",
    level: float = 0.95,
    resamples: int = 10_000,
    seed: int = 0,
) -> dict[str, float]:
    """``{"point", "low", "high"}``: ``statistic`` of all of ``values`` (the strata concatenated) and its
    stratified percentile-bootstrap interval (:func:`bootstrap_ci`)."""
    strata = _strata(values, "values")
    of_one, _ = _statistic(statistic)
    low, high = bootstrap_ci(strata, statistic, level=level, resamples=resamples, seed=seed)
    return {"point": of_one(np.concatenate(strata)), "low": low, "high": high}


def _prob_greater(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + 0.5 P(X == Y) over all pairs, for each row of ``x`` ``[r, n]`` and ``y`` ``[r, m]``."""
    dx, dy = x[:, :, None], y[:, None, :]
    return np.mean(dx > dy, axis=(1, 2)) + 0.5 * np.mean(dx == dy, axis=(1, 2))


def probability_of_improvement(
    x: Strata,
    y: Strata,
    level: float = 0.95,
    resamples: int = 10_000,
    seed: int = 0,
    higher_is_better: bool = True,
) -> dict[str, float]:
    """``{"point", "low", "high"}``: the probability that a run of X beats a run of Y, with its interval.

    Per stratum (task) it is P(X > Y) + 0.5 P(X == Y) over all pairs of an X run and a Y run, i.e. the
    Mann-Whitney U statistic over ``n * m``; with several strata it is the average over them (rliable's
    definition), so ``x`` and ``y`` must have the same number of strata, paired in order. 0.5 means neither
    is better. The interval is a percentile bootstrap resampling x and y independently within each stratum.
    With ``higher_is_better=False`` (e.g. steps-to-solve) "beats" means "is lower": P(X < Y) + 0.5 P(X == Y).
    """
    xs, ys = _strata(x, "x"), _strata(y, "y")
    if len(xs) != len(ys):
        raise ValueError(f"x has {len(xs)} strata and y has {len(ys)}; they must be paired one to one.")
    _check_bootstrap(level, resamples)
    if not higher_is_better:
        xs, ys = [-a for a in xs], [-b for b in ys]
    point = float(np.mean([_prob_greater(a[None], b[None])[0] for a, b in zip(xs, ys)]))
    rng = np.random.default_rng(seed)
    per_resample = max(a.size * b.size + a.size + b.size for a, b in zip(xs, ys))
    dist = np.concatenate(
        [
            np.mean(
                [_prob_greater(_resample(rng, a, count), _resample(rng, b, count)) for a, b in zip(xs, ys)], 0
            )
            for count in _blocks(resamples, per_resample)
        ]
    )
    low, high = _percentile_ci(dist, level)
    return {"point": point, "low": low, "high": high}


# ---------------------------------------------------------------------------------------------- runs


def steps_to_solve(
    eval_history: Sequence[tuple[float, float]], threshold: float, budget: float
) -> tuple[int, bool]:
    """``(frames, solved)``: the frames of the first eval whose mean return is ``>= threshold``, and True;
    else ``(budget, False)``, the value censored at the budget (also when there is no eval). Evals after
    ``budget`` frames are ignored, so every run is judged on the same budget. Statistics of these values are
    lower bounds of the true ones (see the module docstring): report the number solved beside them."""
    frames, returns = _points(eval_history, "eval_history")
    thr, b = _check_number(threshold, "threshold"), _check_budget(budget)
    hits = np.flatnonzero((returns >= thr) & (frames <= b))
    if hits.size:
        return int(frames[hits[0]]), True
    return int(b), False


def steps_until_stays_solved(
    eval_history: Sequence[tuple[float, float]], threshold: float, budget: float
) -> tuple[int, bool]:
    """``(frames, solved)``: the frames of the first eval from which every later eval (up to the end of the
    history, or of the budget) has mean return ``>= threshold``, and True; ``(budget, False)`` when the last
    eval within the budget is below the threshold or there is none. Stricter than :func:`steps_to_solve`: a
    run that solves and then forgets counts from when it solved for good. Evals after ``budget`` are ignored,
    as in :func:`steps_to_solve`, and the same censoring caveats apply."""
    frames, returns = _points(eval_history, "eval_history")
    thr, b = _check_number(threshold, "threshold"), _check_budget(budget)
    keep = frames <= b
    frames, returns = frames[keep], returns[keep]
    if frames.size == 0 or returns[-1] < thr:
        return int(b), False
    below = np.flatnonzero(returns < thr)
    first = below[-1] + 1 if below.size else 0
    return int(frames[first]), True


def area_under_curve(
    points: Sequence[tuple[float, float]],
    budget: float,
    normalise_by: float | None = None,
    initial: float = 0.0,
) -> float:
    """The mean of a curve over ``[0, budget]`` frames: its area divided by ``budget``, optionally divided
    again by ``normalise_by`` (e.g. the target return, giving a fraction of it).

    ``points`` are ``(frames, value)`` pairs: an eval history ``(frames, mean return)`` or training episodes
    ``(frames at the episode's end, return)``. The curve is a step function: each value holds from its frame
    until the next point's frame, the last one until ``budget``; before the first point it is ``initial``
    (0 by default: until a run shows a return it has shown nothing learned, so a run that learns late, or is
    evaluated late, is not credited with its later value for the frames before). Points after ``budget`` are
    ignored; with no point at all the mean is ``initial``. Higher means better *and sooner*, unlike the final
    return alone.
    """
    frames, vals = _points(points, "points")
    b = _check_budget(budget)
    init = _check_number(initial, "initial")
    if normalise_by is not None:
        norm = _check_number(normalise_by, "normalise_by")
        if norm == 0:
            raise ValueError("normalise_by must not be 0.")
    keep = frames <= b
    frames, vals = frames[keep], vals[keep]
    starts = np.concatenate([[0.0], frames])
    ends = np.concatenate([frames, [b]])
    area = float(np.sum(np.concatenate([[init], vals]) * (ends - starts)))
    mean = area / b
    return mean / norm if normalise_by is not None else mean


def step_curve(points: Sequence[tuple[float, float]], grid: Values, initial: float = 0.0) -> np.ndarray:
    """A ``(frames, value)`` list as the step function that :func:`area_under_curve` integrates, read at each
    frame of ``grid``: a value holds from its frame until the next point's, ``initial`` before the first
    (NaN is allowed, for "no data yet"). Runs evaluated at different frames become comparable on one grid."""
    frames, vals = _points(points, "points")
    g = _finite_1d(grid, "grid")
    if not frames.size:
        return np.full(g.shape, float(initial))
    idx = np.searchsorted(frames, g, side="right") - 1
    return np.where(idx >= 0, vals[np.clip(idx, 0, None)], float(initial))


def counts_on_grid(frames: Values, grid: Values) -> np.ndarray:
    """The cumulative count of events (e.g. failures) at each frame of ``grid``: how many of ``frames`` are
    ``<= g`` for each ``g``, as an int array shaped like ``grid``. ``frames`` may be empty and in any order.
    Curves of runs with different event times become comparable (averaged, banded) on a common grid."""
    f = np.asarray(list(frames), dtype=float)
    if f.ndim != 1:
        raise ValueError(f"frames: expected a 1-D sequence of numbers, got shape {f.shape}.")
    if not np.all(np.isfinite(f)):
        raise ValueError("frames: contains NaN or inf.")
    g = _finite_1d(grid, "grid")
    return np.searchsorted(np.sort(f), g, side="right").astype(np.int64)
