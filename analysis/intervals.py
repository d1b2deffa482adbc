"""95 % intervals for claims over seeds, as Agarwal et al. (NeurIPS 2021) and `rliable` make them.

Per task, the mean over seeds with a percentile bootstrap interval (`mean_ci`); across tasks, the
interquartile mean of all task x seed runs (`iqm`, a 25 % trimmed mean of the pooled scores) with a
stratified bootstrap interval, which resamples seeds within each task (`iqm_ci`); and the fraction
of runs where something holds, with a Wilson score interval (`fraction_ci`).

The bootstrap is rliable's, draw for draw: resample ``i`` of a (runs x tasks) score matrix picks,
for every cell, a run of the same task, the whole (runs, tasks) index matrix drawn by
``RandomState(seed).choice(runs, (runs, tasks))`` in turn, and the interval is
``np.percentile`` (linear) of the resampled statistic at 2.5 and 97.5. So, with rliable's global
NumPy seed set to ``seed`` (rliable ignores its ``random_state`` when it draws indices), both give
the same numbers. Scores whose tasks have different numbers of runs, which rliable does not take,
are resampled task by task. NumPy's legacy `RandomState` stream never changes across releases, so a
rebuilt report prints the same digits.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np
from scipy.stats import trim_mean

from paco.errors import PacoError

CONFIDENCE = 0.95
REPS = 50_000
"""Bootstrap resamples, rliable's default."""
IQM_CUT = 0.25
"""The share of the pooled scores that the interquartile mean drops from each end."""
_CELLS_PER_BATCH = 4_000_000
"""Resampled scores held in memory at once (32 MB); batching does not change the draws."""

Scores = Mapping[str, Sequence[float]] | np.ndarray
"""Scores over tasks: ``{task: [score of each run]}`` (tasks may have different numbers of runs) or
rliable's (runs, tasks) matrix."""
Statistic = Callable[[np.ndarray], np.ndarray]
"""Maps (resamples, pooled runs) scores to one value per resample."""


@dataclass(frozen=True)
class Interval:
    """A point estimate over ``n`` runs with its 95 % interval [``low``, ``high``]; the bounds
    are NaN when the runs allow no interval (n = 1, or a single run in every task), and all
    three are NaN when n = 0."""

    estimate: float
    low: float
    high: float
    n: int

    def format(self, digits: int = 2) -> str:
        """The interval as a report prints it: ``0.53 [0.41, 0.66] (n = 5)``, ``0.53 (n = 1, no
        interval)`` or ``no runs (n = 0)``."""
        if self.n == 0:
            return "no runs (n = 0)"
        if math.isnan(self.low):
            return f"{self.estimate:.{digits}f} (n = {self.n}, no interval)"
        return f"{self.estimate:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}] (n = {self.n})"


def mean_ci(values: Sequence[float], seed: int = 0, reps: int = REPS) -> Interval:
    """The mean of ``values`` (one per seed) with its percentile bootstrap interval over seeds."""
    return _bootstrap_interval([_runs("values", values)], _mean, seed, reps)


def iqm(scores: Scores) -> float:
    """The interquartile mean of all runs of all tasks pooled (rliable's ``aggregate_iqm``); NaN
    for no runs."""
    columns = _columns(scores)
    return float(_iqm(_pooled(columns)[np.newaxis])[0]) if columns else math.nan


def iqm_ci(scores: Scores, seed: int = 0, reps: int = REPS) -> Interval:
    """`iqm` over all task x seed runs with its stratified bootstrap interval (seeds resampled
    within each task); n counts the runs."""
    return _bootstrap_interval(_columns(scores), _iqm, seed, reps)


def fraction_ci(flags: Sequence[bool]) -> Interval:
    """The fraction of runs whose flag is true (say, ``transfer > 0``) with its 95 % Wilson score
    interval, which stays inside [0, 1] and is not empty when all or none hold, unlike a bootstrap
    of few runs; the runs count as independent trials."""
    held = np.asarray(flags, dtype=bool)
    if held.ndim != 1:
        raise PacoError(f"flags must be a flat list, not an array of shape {held.shape}")
    n = len(held)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    share = int(held.sum()) / n
    z = NormalDist().inv_cdf(0.5 + CONFIDENCE / 2)
    centre = (share + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(share * (1 - share) / n + z * z / (4 * n * n))
    return Interval(share, max(0.0, centre - half), min(1.0, centre + half), n)


def _mean(pooled: np.ndarray) -> np.ndarray:
    return np.mean(pooled, axis=1)


def _iqm(pooled: np.ndarray) -> np.ndarray:
    return trim_mean(pooled, IQM_CUT, axis=1)


def _bootstrap_interval(columns: list[np.ndarray], statistic: Statistic, seed: int,
                        reps: int) -> Interval:
    """``statistic`` of the pooled runs with the percentile interval of its stratified
    bootstrap; no interval when no task has two runs to resample."""
    n = sum(len(column) for column in columns)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    estimate = float(statistic(_pooled(columns)[np.newaxis])[0])
    if max(len(column) for column in columns) < 2:
        return Interval(estimate, math.nan, math.nan, n)
    if reps < 1:
        raise PacoError(f"bootstrap resamples must be at least 1, not {reps}")
    rng = np.random.RandomState(seed)
    batch = max(1, _CELLS_PER_BATCH // n)
    stats = np.concatenate([statistic(_resamples(columns, rng, min(batch, reps - done)))
                            for done in range(0, reps, batch)])
    alpha = (1.0 - CONFIDENCE) / 2
    low, high = np.percentile(stats, [100 * alpha, 100 * (1.0 - alpha)])
    return Interval(estimate, float(low), float(high), n)


def _resamples(columns: list[np.ndarray], rng: np.random.RandomState, count: int) -> np.ndarray:
    """``count`` stratified resamples of the runs, each pooled as `_pooled` pools the runs:
    every task keeps its number of runs, drawn with replacement from its own runs only."""
    lengths = {len(column) for column in columns}
    if len(lengths) == 1:  # rliable's draw: one (runs, tasks) index matrix per resample
        (runs,) = lengths
        picks = rng.choice(runs, size=(count, runs, len(columns)), replace=True)
        return np.column_stack(columns)[picks, np.arange(len(columns))].reshape(count, -1)
    return np.concatenate([column[rng.choice(len(column), size=(count, len(column)), replace=True)]
                           for column in columns], axis=1)


def _pooled(columns: list[np.ndarray]) -> np.ndarray:
    """All runs in one row: a (runs, tasks) matrix flattened row by row as rliable does, else
    task after task."""
    if len({len(column) for column in columns}) == 1:
        return np.column_stack(columns).ravel()
    return np.concatenate(columns)


def _columns(scores: Scores) -> list[np.ndarray]:
    """Each task's runs, from ``{task: runs}`` or a (runs, tasks) matrix."""
    if isinstance(scores, Mapping):
        columns = [_runs(f"task {task!r}", runs) for task, runs in scores.items()]
        if empty := [task for task, column in zip(scores, columns, strict=True) if not len(column)]:
            raise PacoError(f"no runs for task {', '.join(map(repr, empty))}: leave out a task "
                            "without runs, or it would count as covered")
        return columns
    matrix = np.asarray(scores, dtype=float)
    if matrix.ndim != 2:
        raise PacoError(f"scores must be a (runs, tasks) matrix, not an array of shape {matrix.shape}")
    return [_runs(f"task {j}", matrix[:, j]) for j in range(matrix.shape[1])] if matrix.size else []


def _runs(what: str, values: Sequence[float] | np.ndarray) -> np.ndarray:
    """``values`` as a 1-D float array, refusing non-numbers and non-finite scores."""
    try:
        runs = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise PacoError(f"{what}: scores must be numbers") from None
    if runs.ndim != 1:
        raise PacoError(f"{what}: scores must be a flat list, not an array of shape {runs.shape}")
    if not np.all(np.isfinite(runs)):
        raise PacoError(f"{what}: scores must be finite numbers, got {runs.tolist()}")
    return runs
