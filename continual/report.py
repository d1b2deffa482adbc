"""Forward transfer (Continual World's definition) and the text report of an extension."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from continual.record import ExtensionRecord, GrowthRecord, SearchRecord, StageRecord
from paco.envs import resolve_task, short_name
from paco.errors import PacoError
from paco.run_folder import CONFIG_FILE, METRICS_FILE

Curve = list[tuple[float, float]]
"""(env steps on the task, success) points, in step order; where two points share a step
(a stage's search and growth meet there), the later one is the policy that acts from then on."""


def auc(curve: Curve, budget: float) -> float:
    """Area under a success curve over [0, budget], divided by budget.

    Linear between points, flat after the last point, cut at the budget. A curve that does
    not start at step 0 starts from success 0 there (a policy trained from scratch).
    """
    if budget <= 0:
        raise ValueError("budget must be > 0")
    points = sorted(curve, key=lambda p: p[0])
    if not points or points[0][0] > 0:
        points.insert(0, (0.0, 0.0))
    if points[-1][0] < budget:
        points.append((budget, points[-1][1]))
    area = 0.0
    for (x0, y0), (x1, y1) in zip(points[:-1], points[1:], strict=True):
        if x0 >= budget:
            break
        if x1 > budget:  # cut the last segment at the budget
            y1 = y0 + (y1 - y0) * (budget - x0) / (x1 - x0)
            x1 = budget
        area += (x1 - x0) * (y0 + y1) / 2
    return area / budget


def steps_to(curve: Curve, threshold: float) -> int | None:
    """The first step at which the curve reaches ``threshold``; None if it never does."""
    return next((int(x) for x, y in sorted(curve) if y >= threshold), None)


def matched_curves(curve: Curve, reference: Curve, budget: float) -> tuple[Curve, Curve, float]:
    """Both curves on one grid, and the span they are compared over.

    The span is the budget, cut at the reference's last evaluation: no reference value is
    held past it. The grid is the extension's own evaluation steps in the span, and after its
    last one (its stage is over and its policy no longer changes) the reference's. The
    extension's values there are its last; the reference's must be its own evaluations at
    those steps. Where two of the extension's points share a step, the later one counts (at
    the step where a stage's search ends, growth's first point: growth's policy acts from
    there). A reference missing one of them raises ValueError, which names the step."""
    if not curve or not reference:
        raise ValueError("both curves need at least one point")
    span = min(float(budget), max(x for x, _ in reference))
    ours = dict(sorted(curve, key=lambda p: p[0]))  # a stable sort: the later point stays
    theirs = dict(reference)
    last = max(ours)
    grid = sorted({x for x in ours if x <= span} | {x for x in theirs if last < x <= span})
    missing = [x for x in grid if x > 0 and x not in theirs]
    if missing:
        raise ValueError(f"the reference has no evaluation at step {missing[0]:,.0f} of the "
                         "extension's grid; evaluate it on the same steps (--eval-every)")
    held = ours[last]
    return ([(x, ours.get(x, held)) for x in grid],
            [(x, theirs[x]) for x in grid if x in theirs], span)


def forward_transfer(curve: Curve, reference: Curve, budget: float) -> float | None:
    """Continual World's forward transfer, (AUC - AUC_ref) / (1 - AUC_ref), with both curves
    on the extension's grid over the reference's span (`matched_curves`); None when the
    reference is perfect over it. A from-scratch reference not evaluated at step 0 starts
    from success 0 there (`auc`)."""
    ours, theirs, span = matched_curves(curve, reference, budget)
    if span <= 0:
        return None
    ref = auc(theirs, span)
    if ref >= 1.0:
        return None
    return (auc(ours, span) - ref) / (1.0 - ref)


def mean_curve(curves: list[Curve]) -> Curve:
    """Several runs' mean success at the steps where every one of them was evaluated (one
    curve: itself)."""
    common = set.intersection(*({x for x, _ in c} for c in curves))
    return [(x, sum(dict(c)[x] for c in curves) / len(curves)) for x in sorted(common)]


def learned_row(stages: list[str], task: str) -> int:
    """The forgetting matrix's row where ``task`` was learned: its own stage's, or 0 (the
    base) for a base task. ``stages`` labels the rows, row 0 the base."""
    return stages.index(task) if task in stages else 0


def sequence_metrics(tasks: list[str], stages: list[str],
                     success: list[list[float | None]]) -> dict[str, Any]:
    """Continual World's average success and forgetting, from a forgetting matrix.

    ``success[i][j]`` is task j's success after row i: row 0 is the base, row i the end of
    stage ``stages[i]`` (None where the task was not yet learned). A task's forgetting is its
    success at the end of its own stage (a base task: the base's) minus its success after the
    last stage; average success is the mean over all tasks after the last stage."""
    final = success[-1]
    forgetting = {}
    for j, task in enumerate(tasks):
        before, after = success[learned_row(stages, task)][j], final[j]
        forgetting[task] = None if before is None or after is None else before - after
    measured = [v for v in final if v is not None]
    drops = [v for v in forgetting.values() if v is not None]
    return {"average_success": sum(measured) / len(measured) if measured else None,
            "forgetting": forgetting,
            "mean_forgetting": sum(drops) / len(drops) if drops else None}


def reference_curve(run_dir: Path) -> tuple[str, Curve]:
    """The task and success curve of a from-scratch single-task ``paco train`` run."""
    try:
        saved = json.loads((run_dir / CONFIG_FILE).read_text())
        with open(run_dir / METRICS_FILE, newline="") as f:
            rows = list(csv.DictReader(f))
        tasks = saved["tasks"]
        if not isinstance(tasks, list):
            raise ValueError("its tasks are not a list")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise PacoError(f"--reference {run_dir} is not a readable paco run folder: {e}") from None
    if len(tasks) != 1:
        raise PacoError(f"--reference {run_dir} trains {len(tasks)} tasks; it must train exactly "
                        "one (the new task, from scratch)")
    task = resolve_task(str(tasks[0]), notify=False)
    column = f"success_{task}"
    if not rows or column not in rows[0]:
        raise PacoError(f"--reference {run_dir} has no evaluations of {task} in {METRICS_FILE}")
    try:  # an empty cell is an evaluation that did not log this column; it is left out
        return task, [(float(r["env_steps"]), float(r[column])) for r in rows if r[column]]
    except (TypeError, ValueError) as e:
        raise PacoError(f"--reference {run_dir / METRICS_FILE} holds a value that is not a "
                        f"number ({e})") from None


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def _updates_line(part: SearchRecord | GrowthRecord) -> str:
    """A phase's updates, masked updates and critic loss from start to end."""
    stats = part.stats
    return (f"{part.updates} updates, {stats['masked_updates']} masked as extreme; critic loss "
            f"{_num(stats['critic_loss_start'])} -> {_num(stats['critic_loss_end'])} "
            f"(means of its first and last updates)")


def _num(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.4g}"


DECISIONS = {
    "subspace": "solved in the subspace (Φ unchanged)",
    "grown": "grown: Φ got {groups} new group(s) per layer",
    "subspace-below-threshold": "kept in the subspace below the threshold (--grow-groups 0)",
    "finetuned": "fine-tuned: all of Φ and w_new trained on it (--method finetune)",
}
"""How the report words each stage decision."""


def _masked_warnings(stage: StageRecord, tuned: str) -> list[str]:
    """A WARNING line for each phase whose updates were all masked as extreme."""
    lines = []
    for name, part in (("search", stage.search), (tuned, stage.growth)):
        if part and part.updates and part.stats.get("masked_updates") == part.updates:
            lines.append(f"  WARNING:      all {part.updates} updates of the {name} were masked as "
                         "extreme (non-finite loss): the new task learned nothing there")
    return lines


def format_stage(stage: StageRecord, index: int, count: int) -> str:
    """The lines of the report for one stage."""
    decision = DECISIONS[stage.decision].format(groups=stage.k_after - stage.k_before)
    tuned = "fine-tuning" if stage.decision == "finetuned" else "growth"
    found, old = stage.search, stage.old_tasks
    lines = [f"stage {index}/{count}: {stage.task}", *_masked_warnings(stage, tuned)]
    lines += [
        f"  decision:     {decision}",
        f"  search:       {found.strategy}, best success {found.best.success:.2f} "
        f"(threshold {stage.threshold:.2f}) after {found.steps} steps; "
        f"best candidate: {found.chosen}",
    ]
    if found.updates:
        lines.append(f"  search SAC:   {_updates_line(found)}")
    if g := stage.growth:
        lines.append(f"  {tuned + ':':<13} {g.steps} SAC steps, best success {g.best.success:.2f}")
        if g.updates:
            lines.append(f"  {tuned + ' SAC:':<13} {_updates_line(g)}")
    floats = "" if stage.policy_floats is None else f" ({stage.policy_floats:,} policy floats)"
    distinct = "" if stage.distinct_episodes is None else f", {stage.distinct_episodes} distinct"
    lines += [
        f"  new task:     success {stage.success:.2f} as `paco eval` measures it "
        f"({stage.episodes} episodes{distinct}, not the ones the search scored)",
        f"  env steps:    {stage.steps} learning + {stage.eval_steps} in evaluations",
        f"  K:            {stage.k_before} -> {stage.k_after}{floats}",
        f"  forgetting:   max |Δaction| on the old tasks = {old.max_abs_action_diff:g} "
        f"({old.probe_observations} probe observations; "
        + ", ".join(f"{k} {v:g}" for k, v in old.action_diff_by_path.items()) + ")",
    ]
    for task, before in old.success_before.items():
        lines.append(f"    {task:<28} success {before:.2f} -> {old.success_after[task]:.2f}")
    if stage.transfer is not None:
        lines.append(f"  forward transfer: {_pct(stage.transfer.value)}")
    lines.append(f"  wall time:    {stage.wall_time_s / 60:.1f} min")
    return "\n".join(lines)


def format_report(record: ExtensionRecord) -> str:
    """The whole report: every stage, then the forgetting summary and the output files."""
    stages = record.stages
    parts = [format_stage(s, i + 1, len(stages)) for i, s in enumerate(stages)]
    drift = max((s.old_tasks.max_abs_action_diff for s in stages), default=0.0)
    summary = [f"forgetting over all stages: max |Δaction| = {drift:g}"]
    if metrics := record.metrics:
        drops = ", ".join(f"{short_name(t)} {_pct(v)}" for t, v in metrics.forgetting.items())
        summary.append(f"after the last stage: average success {_pct(metrics.average_success)}"
                       f"; forgetting (success drop) {drops}")
    if record.forward_transfer:
        summary.append(f"mean forward transfer: {_pct(record.forward_transfer.mean)}")
    summary += [f"extended checkpoint: {record.checkpoint}",
                f"report: {record.report}"]
    return "\n\n".join(parts) + "\n\n" + "\n".join(summary)
