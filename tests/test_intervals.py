"""analysis.intervals: the IQM, the stratified and per-task percentile bootstraps, the Wilson
fraction, against hand computations and, where it imports, rliable itself."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis import intervals
from analysis.intervals import Interval, fraction_ci, iqm, iqm_ci, mean_ci
from paco.errors import PacoError


def test_iqm_drops_a_quarter_of_the_pooled_scores_from_each_end():
    matrix = np.array([[0.9, 0.1, 0.4, 0.0],
                       [0.2, 0.7, 1.0, 0.5]])  # 8 runs: drop 0.0, 0.1 and 0.9, 1.0
    assert iqm(matrix) == pytest.approx((0.2 + 0.4 + 0.5 + 0.7) / 4, abs=1e-15)
    six = np.array([[5.0, 1.0], [3.0, 2.0], [8.0, 4.0]])  # 6 runs: int(1.5) = 1 cut each side
    assert iqm(six) == pytest.approx((2.0 + 3.0 + 4.0 + 5.0) / 4, abs=1e-15)
    ragged = {"a": [0.3, 0.9, 0.1], "b": [0.6]}  # 4 runs pooled: drop 0.1 and 0.9
    assert iqm(ragged) == pytest.approx((0.3 + 0.6) / 2, abs=1e-15)
    assert iqm_ci(ragged, reps=10).estimate == iqm(ragged)


def test_stratified_resamples_draw_each_task_from_its_own_runs():
    tasks = {"a": [0.1, 0.2, 0.3], "b": [10.1, 10.5], "c": [20.2, 20.4, 20.9, 20.6]}
    for scores in (tasks, {name: runs[:2] for name, runs in tasks.items()}):
        columns = [np.array(runs) for runs in scores.values()]
        rows = intervals._resamples(columns, np.random.RandomState(1), 500)
        assert rows.shape == (500, sum(map(len, columns)))
        for column in columns:
            taken = (rows >= column.min()) & (rows <= column.max())
            assert np.all(taken.sum(axis=1) == len(column))  # every resample keeps the task's count
            assert np.all(np.isin(rows[taken], column))  # of the task's own runs only


def test_stratified_bootstrap_keeps_the_iqm_to_the_middle_tasks():
    # 4 tasks x 2 runs in disjoint ranges: every stratified resample trims exactly tasks 0 and 3,
    # so its IQM is the mean of two resampled runs of task 1 and two of task 2.
    matrix = np.array([[0.0, 10.0, 20.0, 30.0],
                       [1.0, 11.0, 21.0, 31.0]])
    estimate = iqm_ci(matrix, seed=3, reps=4000)
    assert estimate.estimate == pytest.approx(15.5)
    # A pooled (unstratified) resample often keeps a run of task 0 in the middle half: below 15.
    assert (estimate.low, estimate.high) == (15.0, 16.0)  # all-low and all-high draws, 1/16 each


def test_percentile_interval_matches_a_hand_computation():
    values = [0.0, 1.0, 3.0]
    reps = 5
    draws = np.random.RandomState(4).choice(3, size=(reps, 3, 1))  # rliable's (runs, tasks) draws
    means = sorted(sum(values[i] for i in draw.ravel()) / 3 for draw in draws)

    def linear_percentile(q: float) -> float:
        rank = q / 100 * (reps - 1)
        below = math.floor(rank)
        return means[below] + (rank - below) * (means[min(below + 1, reps - 1)] - means[below])

    got = mean_ci(values, seed=4, reps=reps)
    assert got.estimate == pytest.approx(4 / 3)
    assert got.low == pytest.approx(linear_percentile(2.5), abs=1e-12)
    assert got.high == pytest.approx(linear_percentile(97.5), abs=1e-12)
    assert got.n == 3


def test_estimates_are_reproducible_for_a_seed_and_batch_size(monkeypatch):
    scores = {"a": [0.2, 0.5, 0.9], "b": [0.1, 0.3, 0.35], "c": [0.7, 0.8, 0.6]}
    first = iqm_ci(scores, seed=11, reps=3000)
    assert iqm_ci(scores, seed=11, reps=3000) == first
    assert iqm_ci(scores, seed=12, reps=3000) != first
    monkeypatch.setattr(intervals, "_CELLS_PER_BATCH", 7)  # 3000 resamples in batches of 1
    assert iqm_ci(scores, seed=11, reps=3000) == first
    assert mean_ci([0.2, 0.5, 0.9], seed=11, reps=3000) == mean_ci(np.array([0.2, 0.5, 0.9]), seed=11,
                                                                    reps=3000)


def test_one_run_gives_no_interval_and_no_runs_no_estimate():
    one = mean_ci([0.4])
    assert (one.estimate, one.n) == (0.4, 1) and math.isnan(one.low) and math.isnan(one.high)
    assert one.format() == "0.40 (n = 1, no interval)"
    per_task = iqm_ci({"a": [0.1], "b": [0.5], "c": [0.9]})  # one seed per task: nothing to resample
    assert (per_task.estimate, per_task.n) == (0.5, 3) and math.isnan(per_task.low)
    for none in (mean_ci([]), iqm_ci({}), iqm_ci(np.empty((0, 4))), fraction_ci([])):
        assert none.n == 0 and all(math.isnan(x) for x in (none.estimate, none.low, none.high))
        assert none.format() == "no runs (n = 0)"
    assert math.isnan(iqm({}))


def test_format_prints_the_estimate_interval_and_n():
    assert Interval(0.534, 0.4149, 0.66, 5).format() == "0.53 [0.41, 0.66] (n = 5)"
    assert Interval(53.4, 41.49, 66.0, 5).format(digits=1) == "53.4 [41.5, 66.0] (n = 5)"


@pytest.mark.parametrize(("scores", "message"), [
    ({"a": [0.1, float("nan")]}, "task 'a': scores must be finite"),
    ({"a": [0.1], "b": []}, "no runs for task 'b'"),
    (np.zeros((2, 3, 4)), "must be a (runs, tasks) matrix"),
    ({"a": ["x", "y"]}, "task 'a': scores must be numbers"),
    ({"a": [[0.1, 0.2]]}, "task 'a': scores must be a flat list"),
])
def test_bad_scores_are_one_line_errors(scores, message):
    with pytest.raises(PacoError, match=message.replace("(", r"\(").replace(")", r"\)")):
        iqm_ci(scores)


def test_bad_resample_count_and_flags_are_errors():
    with pytest.raises(PacoError, match="at least 1, not 0"):
        mean_ci([0.1, 0.2], reps=0)
    with pytest.raises(PacoError, match=r"flags must be a flat list, not an array of shape \(1, 2\)"):
        fraction_ci([[True, False]])


def test_fraction_has_the_wilson_interval():
    # Published 95 % Wilson intervals: 0/10 -> [0, 0.2775], 5/10 -> [0.2366, 0.7634], 10/10 the mirror.
    for hits, (low, high) in ((0, (0.0, 0.2775)), (5, (0.2366, 0.7634)), (10, (0.7225, 1.0))):
        got = fraction_ci([True] * hits + [False] * (10 - hits))
        assert (got.estimate, got.n) == (hits / 10, 10)
        assert (got.low, got.high) == (pytest.approx(low, abs=5e-5), pytest.approx(high, abs=5e-5))
    assert fraction_ci(np.array([0.3, -0.1, 0.2]) > 0).format() == "0.67 [0.21, 0.94] (n = 3)"


def _rliable():
    """rliable's library and metrics, or a skip where it does not import (it needs arch < 8,
    which fails to import beside pandas 3)."""
    try:
        from rliable import library, metrics
    except Exception as e:  # any failure to import (not only ImportError) leaves no reference
        pytest.skip(f"rliable does not import here: {type(e).__name__}")
    return library, metrics


def test_agrees_with_rliable_draw_for_draw():
    library, metrics = _rliable()
    matrix = np.random.RandomState(0).uniform(size=(5, 10))
    saved = np.random.get_state()
    try:
        np.random.seed(3)  # rliable draws its indices from NumPy's global generator
        point, bounds = library.get_interval_estimates(
            {"m": matrix}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=2000)
        np.random.seed(5)
        _, mean_bounds = library.get_interval_estimates({"m": matrix[:, :1]}, np.mean, reps=2000)
    finally:
        np.random.set_state(saved)
    assert iqm_ci(matrix, seed=3, reps=2000) == Interval(point["m"][0], bounds["m"][0, 0],
                                                         bounds["m"][1, 0], 50)
    mine = mean_ci(matrix[:, 0], seed=5, reps=2000)
    assert (mine.low, mine.high) == (mean_bounds["m"][0], mean_bounds["m"][1])
