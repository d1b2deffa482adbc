"""The extension benchmark's results, from its records (``results/benchmark``).

Per task: forward transfer (Continual World's, against the mean of the task's from-scratch
reference seeds) of the default ``paco extend`` and of fine-tuning, each as a mean with its
95 % bootstrap interval over seeds; the first step at which each side reaches 0.8; the final
success; K after the stage; and the old tasks' largest action change. Over the benchmark: the
interquartile mean of forward transfer over every task × seed run with its stratified bootstrap
interval, and the fraction of runs with forward transfer above 0. Tasks whose runs have not all
finished count with the seeds that have; `Summary.complete` says how many are whole.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

from analysis.intervals import Interval, fraction_ci, iqm_ci, mean_ci
from continual.record import StageRecord, read_record
from continual.report import Curve, forward_transfer, mean_curve, reference_curve, steps_to

THRESHOLD = 0.8
METHODS = {"ext": "paco", "ft": "finetune"}
"""The extension sides of the benchmark, by their run folders' prefix."""


@dataclass(frozen=True)
class Side:
    """One method's runs of one task, by seed."""

    seeds: list[int]
    forward_transfer: list[float | None]
    """None where the reference is perfect over the budget (no transfer is defined)."""
    first_success: list[int | None]
    final_success: list[float]
    k_after: list[int]
    max_action_diff: list[float]


@dataclass(frozen=True)
class TaskResult:
    task: str
    reference_seeds: list[int]
    reference_first_success: list[int | None]
    reference_final_success: list[float]
    sides: dict[str, Side]
    """By method (`METHODS`' values); a method with no finished run is absent."""


@dataclass(frozen=True)
class Summary:
    tasks: list[TaskResult]
    complete: int
    """Tasks with every planned seed of every side recorded."""
    forward_transfer_iqm: dict[str, Interval]
    positive_fraction: dict[str, Interval]


def _seed(folder: Path) -> int:
    return int(folder.name.rsplit("-s", 1)[1])


def _side(stages: list[tuple[int, StageRecord]], reference: Curve | None, budget: int) -> Side:
    curves = [s.curve for _, s in stages]
    return Side(
        seeds=[seed for seed, _ in stages],
        forward_transfer=[None if reference is None else forward_transfer(c, reference, budget)
                          for c in curves],
        first_success=[steps_to(c, THRESHOLD) for c in curves],
        final_success=[s.success for _, s in stages],
        k_after=[s.k_after for _, s in stages],
        max_action_diff=[s.old_tasks.max_abs_action_diff for _, s in stages])


def task_result(runs: Path, task: str, budget: int) -> TaskResult | None:
    """One task's runs under ``runs/TASK``; None if none has finished."""
    folder = runs / task
    refs = sorted((f for f in folder.glob("ref-s*") if (f / "metrics.csv").exists()), key=_seed)
    ref_curves = [reference_curve(f)[1] for f in refs]
    reference = mean_curve(ref_curves) if ref_curves else None
    sides = {}
    for prefix, method in METHODS.items():
        done = sorted((f for f in folder.glob(f"{prefix}-s*") if (f / "extension.json").exists()),
                      key=_seed)
        if done:
            stages = [(_seed(f), read_record(f / "extension.json").stages[0]) for f in done]
            sides[method] = _side(stages, reference, budget)
    if not refs and not sides:
        return None
    return TaskResult(task, [_seed(f) for f in refs], [steps_to(c, THRESHOLD) for c in ref_curves],
                      [c[-1][1] for c in ref_curves], sides)


def summarize(study: dict, runs: Path) -> Summary:
    """The benchmark ``study`` (its tasks.json) from the records under ``runs``."""
    budget = int(study["budget"]["steps"])
    results = [r for r in (task_result(runs, t, budget) for t in study["tasks"]) if r]
    planned = len(study["seeds"])
    complete = sum(len(r.reference_seeds) == planned and len(r.sides) == len(METHODS)
                   and all(len(s.seeds) == planned for s in r.sides.values()) for r in results)
    iqm, positive = {}, {}
    for method in METHODS.values():
        scores = {r.task: [v for v in r.sides[method].forward_transfer if v is not None]
                  for r in results if method in r.sides and r.reference_seeds}
        scores = {t: v for t, v in scores.items() if v}
        flat = [v for v in scores.values() for v in v]
        iqm[method] = iqm_ci(scores, seed=0) if scores else Interval(float("nan"), float("nan"),
                                                                      float("nan"), 0)
        positive[method] = fraction_ci([v > 0 for v in flat])
    return Summary(results, complete, iqm, positive)


def _number(x: float) -> float | None:
    return None if math.isnan(x) else x


def _interval(i: Interval) -> dict:
    """An interval as JSON: null where there is no estimate or no interval."""
    return {"estimate": _number(i.estimate), "low": _number(i.low), "high": _number(i.high),
            "n": i.n}


def commits(runs: Path) -> list[str]:
    """The paco commits the benchmark's run records were made at."""
    return sorted({json.loads(f.read_text())["versions"].get("paco_commit", "unknown")
                   for f in runs.glob("*/*/config.json")})


def summary_json(study: dict, summary: Summary, runs: Path) -> str:
    """``summary.json``: every number of the benchmark's tables, with the plan they come
    from and the commits that made them, for readers and scripts."""
    interval = _interval
    data = {"tasks": study["tasks"], "seeds": study["seeds"], "budget": study["budget"],
            "commits": commits(runs),
            "tasks_with_records": len(summary.tasks), "tasks_complete": summary.complete,
            "forward_transfer_iqm": {m: interval(i) for m, i in summary.forward_transfer_iqm.items()},
            "fraction_forward_transfer_above_0": {m: interval(i)
                                                  for m, i in summary.positive_fraction.items()},
            "per_task": [asdict(r) for r in summary.tasks]}
    data["per_task_forward_transfer"] = {
        r.task: {m: interval(mean_ci([v for v in s.forward_transfer if v is not None], seed=0))
                 for m, s in r.sides.items()} for r in summary.tasks}
    return json.dumps(data, indent=2, allow_nan=False) + "\n"
