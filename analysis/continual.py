"""Views of a ``paco extend`` report: the forgetting matrix, K over the stages, and each new
task's learning curve.

The forgetting matrix shows, after each stage (row), the success on every task (column):
a column that fades down the rows is a task being forgotten. The second figure shows how many
parameter groups Φ holds after each stage, marking the stages where it had to grow. The third
shows each stage's new-task success against its learning env steps (search, then growth),
beside a from-scratch one-task run of that task where one is given (forward transfer's
reference).
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.image import AxesImage
from matplotlib.patches import Rectangle
from matplotlib.ticker import FuncFormatter

from analysis import style
from analysis.loader import Extension
from continual.record import StageRecord
from continual.report import Curve, forward_transfer, learned_row, sequence_metrics
from paco.envs import short_name

_DECISIONS = {  # how each stage decision is drawn: marker, colour, filled, legend text
    "grown": ("^", style.OKABE_ITO[3], True, "Φ grown"),
    "subspace": ("o", style.OKABE_ITO[0], False, "solved in Φ's subspace"),
    "subspace-below-threshold": ("X", style.OKABE_ITO[6], True, "kept in the subspace, unsolved"),
    "finetuned": ("D", style.OKABE_ITO[5], True, "fine-tuned (nothing protected)"),
}


def forgetting(ext: Extension, stem: Path) -> list[Path]:
    """The stages × tasks success heatmap (PNG, PDF) and its values as CSV."""
    percent = 100.0 * ext.success
    csv = stem.with_name(stem.name + ".csv")
    csv.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(percent, index=pd.Index(ext.stage_labels, name="after_stage"),
                 columns=ext.tasks).to_csv(csv, float_format="%.1f")
    fig, ax = style.new_figure(1.8 + 0.8 * len(ext.tasks), 1.4 + 0.45 * len(ext.stage_labels))
    image = _matrix(ax, ext)
    ax.set_title(f"Forgetting matrix: success (%) on each task\n{ext.name} ({ext.method})")
    fig.colorbar(image, ax=ax, shrink=0.8, label="success (%)")
    return [*style.save(fig, stem), csv]


def _matrix(ax: plt.Axes, ext: Extension) -> AxesImage:
    """Draw ``ext``'s forgetting matrix on ``ax``, with its values, the task each stage
    learned outlined."""
    tasks = [short_name(t) for t in ext.tasks]
    labels = [short_name(s) for s in ext.stage_labels]
    percent = 100.0 * ext.success
    image = ax.imshow(np.ma.masked_invalid(percent), cmap=style.SEQUENTIAL, vmin=0, vmax=100,
                      aspect="auto")
    ax.set_xticks(range(len(tasks)), tasks, rotation=35, ha="right")
    ax.set_yticks(range(len(labels)), labels)
    ax.tick_params(length=0)
    for spine in ax.spines.values():
        spine.set_visible(False)
    for (i, j), value in np.ndenumerate(percent):
        if not np.isnan(value):
            ax.text(j, i, f"{value:.0f}", ha="center", va="center", fontsize=9,
                    color="black" if value > 55 else "white")
    for i, stage_task in enumerate(ext.stage_labels):  # outline the task each stage learned
        if stage_task in ext.tasks:
            j = ext.tasks.index(stage_task)
            ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="black",
                                   linewidth=2.0))
    ax.set_xlabel("task (outlined: the task the stage learned)")
    ax.set_ylabel("after stage (in order)")
    return image


def groups(ext: Extension, stem: Path) -> list[Path]:
    """K before the first stage and after each one, marked by each stage's decision."""
    k = [ext.stages[0].k_before] + [s.k_after for s in ext.stages]
    labels = ["base"] + [short_name(s.task) for s in ext.stages]
    fig, ax = style.new_figure(1.6 + 0.9 * len(labels), 3.6)
    x = np.arange(len(k))
    ax.step(x, k, where="post", color=style.OKABE_ITO[0], linewidth=1.8, zorder=2)
    ax.scatter([0], [k[0]], s=40, color=style.OKABE_ITO[0], zorder=3)
    for decision in dict.fromkeys(s.decision for s in ext.stages):
        marker, colour, filled, text = _DECISIONS.get(
            decision, ("s", style.OKABE_ITO[4], True, decision))
        at = [i + 1 for i, s in enumerate(ext.stages) if s.decision == decision]
        ax.scatter(at, [k[i] for i in at], s=70, marker=marker, zorder=3, label=text,
                   facecolor=colour if filled else "white", edgecolor=colour, linewidth=1.5)
    ax.set_xticks(x, labels, rotation=35, ha="right")
    ax.set_xlabel("stage")
    ax.set_ylabel("K (parameter groups)")
    ax.set_ylim(0, max(k) + 1)
    ax.yaxis.get_major_locator().set_params(integer=True)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title("Parameter groups over the stages")
    ax.legend(loc="lower right", frameon=False)
    return style.save(fig, stem)


def new_tasks(ext: Extension, references: dict[str, Curve], stem: Path) -> list[Path]:
    """One panel per stage: the new task's success (%) against the stage's learning env
    steps, a dotted line where Φ grew, and the from-scratch reference of that task (dashed)
    where ``references`` has one, over the stage's budget (forward transfer's)."""
    fig, axes = style.new_panels(len(ext.stages), 4.2, 3.0, columns=3)
    for ax, stage in zip(axes, ext.stages, strict=True):
        steps = [p[0] for p in stage.curve]
        ax.plot(steps, [100 * p[1] for p in stage.curve], marker="o", markersize=3,
                color=style.OKABE_ITO[0], label="paco extend")
        _draw_reference(ax, references.get(stage.task, []), max([*steps, ext.budget]))
        if stage.growth is not None:
            ax.axvline(growth_start(stage), color=style.OKABE_ITO[3], linestyle=":",
                       label=f"Φ grew (K {stage.k_before} → {stage.k_after})")
        _finish_panel(ax, stage.task)
    fig.suptitle(f"New tasks: success while learning ({ext.name}, {ext.method})")
    return style.save(fig, stem)


def growth_start(stage: StageRecord) -> int:
    """The learning env steps in the stage at which Φ grew (or fine-tuning began): where the
    search ended."""
    return stage.search.steps


def _draw_reference(ax: plt.Axes, reference: Curve, end: float) -> None:
    """A task's from-scratch curve, dashed, up to ``end`` env steps (none: nothing drawn)."""
    ref = [p for p in reference if p[0] <= end]
    if ref:
        ax.plot([p[0] for p in ref], [100 * p[1] for p in ref], linestyle="--", marker=".",
                color=style.OKABE_ITO[1], label="from scratch")


def _finish_panel(ax: plt.Axes, task: str) -> None:
    """Axes, grid, title and legend of a new task's success panel."""
    ax.set_ylim(-5, 105)
    ax.set_xlabel("learning env steps in the stage")
    ax.set_ylabel("success (%)")
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: style.format_steps(x)))
    ax.grid(alpha=0.3)
    ax.set_title(short_name(task))
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", frameon=False, fontsize="small")


def task_metrics(ext: Extension, references: dict[str, Curve]) -> pd.DataFrame:
    """Continual World's metrics per task: where it was learned, its success at the end of
    that stage and after the last one, the drop between them (forgetting), and each new
    task's forward transfer: against its reference in ``references`` if there is one, else
    as ``paco extend`` measured it (both on the stage's own evaluation grid)."""
    matrix = _success_rows(ext)
    metrics = sequence_metrics(ext.tasks, ext.stage_labels, matrix)
    stages = {s.task: s for s in ext.stages}
    rows = []
    for j, task in enumerate(ext.tasks):
        learned = learned_row(ext.stage_labels, task)
        row = {"report": ext.name, "method": ext.method, "task": task,
               "learned_in": ext.stage_labels[learned] if learned else "base",
               "success_own_stage": matrix[learned][j], "success_final": matrix[-1][j],
               "forgetting": metrics["forgetting"][task], "forward_transfer": None,
               "transfer_against": ""}
        if task in stages:
            row.update(_transfer(stages[task], references.get(task), ext.budget))
        rows.append(row)
    return pd.DataFrame(rows)


def _success_rows(ext: Extension) -> list[list[float | None]]:
    """The forgetting matrix as lists, None where a task was not yet learned."""
    return [[None if np.isnan(v) else float(v) for v in row] for row in ext.success]


def _transfer(stage: StageRecord, reference: Curve | None, budget: int) -> dict[str, object]:
    if reference is None or budget <= 0:
        measured = stage.transfer.value if stage.transfer else None
        return {"forward_transfer": measured,
                "transfer_against": "paco extend --reference" if measured is not None else ""}
    try:
        return {"forward_transfer": forward_transfer(stage.curve, reference, budget),
                "transfer_against": "--runs"}
    except ValueError as e:
        print(f"note: {stage.task}: no forward transfer against --runs: {e}", file=sys.stderr)
        return {"forward_transfer": None, "transfer_against": ""}


def parameters(ext: Extension) -> pd.DataFrame:
    """K and the policies' floats (Φ and W) of the base and after each stage: PaCo's price."""
    return pd.DataFrame(
        [{"report": ext.name, "after_stage": "base", "k": ext.stages[0].k_before,
          "policy_floats": ext.base_policy_floats}]
        + [{"report": ext.name, "after_stage": s.task, "k": s.k_after,
            "policy_floats": s.policy_floats} for s in ext.stages])


def _fmt(value: object, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return f"{value:,}" if isinstance(value, int) else str(value)


def _markdown(frame: pd.DataFrame, columns: dict[str, str]) -> str:
    head = "| " + " | ".join(columns.values()) + " |"
    lines = [head, "|" + "---|" * len(columns)]
    for _, row in frame.iterrows():
        lines.append("| " + " | ".join(_fmt(_plain(row[c])) for c in columns) + " |")
    return "\n".join(lines)


def _plain(value: object) -> object:
    """A pandas cell as a Python value (None for a missing one)."""
    if value is None or pd.isna(value):
        return None
    return value.item() if hasattr(value, "item") else value


_TASK_COLUMNS = {"task": "task", "learned_in": "learned in", "success_own_stage":
                 "success at the end of its stage", "success_final": "after the last stage",
                 "forgetting": "forgetting", "forward_transfer": "forward transfer"}


def summary(ext: Extension, tasks: pd.DataFrame) -> dict[str, object]:
    """The sequence's headline numbers: average success after the last stage, mean
    forgetting, mean forward transfer over the new tasks that have one, and the last K and
    policy floats."""
    fts = [v for v in tasks["forward_transfer"] if _plain(v) is not None]
    seq = sequence_metrics(ext.tasks, ext.stage_labels, _success_rows(ext))
    return {"average_success": seq["average_success"], "mean_forgetting": seq["mean_forgetting"],
            "mean_forward_transfer": float(np.mean(fts)) if fts else None,
            "k": ext.stages[-1].k_after, "policy_floats": ext.stages[-1].policy_floats}


def metrics(ext: Extension, references: dict[str, Curve], stem: Path) -> list[Path]:
    """``stem.md`` (the headline numbers, the per-task table, parameters per stage) and
    ``stem.csv`` (the per-task table)."""
    tasks, params = task_metrics(ext, references), parameters(ext)
    head = summary(ext, tasks)
    text = "\n\n".join([
        f"# {ext.name} ({ext.method}): {len(ext.stages)} stage(s)",
        f"Average success after the last stage: {_fmt(head['average_success'])} over "
        f"{len(tasks)} tasks; mean forgetting {_fmt(head['mean_forgetting'])}; mean forward "
        f"transfer {_fmt(head['mean_forward_transfer'])} (stage budget {ext.budget:,} env steps).",
        _markdown(tasks, _TASK_COLUMNS),
        "Parameters per stage:",
        _markdown(params, {"after_stage": "after", "k": "K", "policy_floats": "policy floats"}),
    ])
    md, csv = stem.with_name(stem.name + ".md"), stem.with_name(stem.name + ".csv")
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text(text + "\n")
    tasks.to_csv(csv, index=False)
    return [md, csv]


def write(ext: Extension, out: Path, references: dict[str, Curve] | None = None) -> list[Path]:
    """``forgetting.{png,pdf,csv}``, ``groups.{png,pdf}``, ``new_tasks.{png,pdf}`` and
    ``metrics.{md,csv}`` in ``out``; ``references`` maps a new task to its from-scratch
    success curve."""
    references = references or {}
    return [*forgetting(ext, out / "forgetting"), *groups(ext, out / "groups"),
            *new_tasks(ext, references, out / "new_tasks"), *metrics(ext, references, out / "metrics")]


def compare(exts: list[Extension], out: Path,
            references: dict[str, Curve] | None = None) -> list[Path]:
    """Several reports side by side (for example PaCo and the fine-tuning baseline on one
    sequence): ``comparison_forgetting.{png,pdf}``, ``comparison_new_tasks.{png,pdf}`` (each
    new task's curve per report, beside its reference) and ``comparison.{md,csv}``."""
    references = references or {}
    return [*_compare_forgetting(exts, out / "comparison_forgetting"),
            *_compare_new_tasks(exts, references, out / "comparison_new_tasks"),
            *_comparison_table(exts, references, out)]


def _compare_forgetting(exts: list[Extension], stem: Path) -> list[Path]:
    """The reports' forgetting matrices in one figure, one panel each."""
    fig, axes = style.new_panels(len(exts), 1.8 + 0.8 * max(len(e.tasks) for e in exts),
                                 1.6 + 0.45 * max(len(e.stage_labels) for e in exts),
                                 columns=len(exts))
    for ax, ext in zip(axes, exts, strict=True):
        image = _matrix(ax, ext)
        ax.set_title(f"{ext.name} ({ext.method})")
    fig.colorbar(image, ax=axes, shrink=0.8, label="success (%)")
    fig.suptitle("Forgetting matrices: success (%) on each task after each stage")
    return style.save(fig, stem)


def _compare_new_tasks(exts: list[Extension], references: dict[str, Curve],
                       stem: Path) -> list[Path]:
    """One panel per new task: its curve in each report that learned it, beside its
    reference over the largest budget."""
    tasks = list(dict.fromkeys(s.task for e in exts for s in e.stages))
    fig, axes = style.new_panels(len(tasks), 4.2, 3.0, columns=3)
    budget = max(e.budget for e in exts)
    colours = [c for k, c in enumerate(style.OKABE_ITO) if k != 1]  # 1: the reference's
    for ax, task in zip(axes, tasks, strict=True):
        for i, ext in enumerate(exts):
            stage = next((s for s in ext.stages if s.task == task), None)
            if stage and stage.curve:
                ax.plot([p[0] for p in stage.curve], [100 * p[1] for p in stage.curve],
                        marker="o", markersize=3, color=colours[i % len(colours)],
                        label=f"{ext.name} ({ext.method})")
        _draw_reference(ax, references.get(task, []), budget)
        _finish_panel(ax, task)
    fig.suptitle("New tasks: success while learning, per report")
    return style.save(fig, stem)


def _comparison_table(exts: list[Extension], references: dict[str, Curve],
                      out: Path) -> list[Path]:
    """``comparison.md`` (each report's headline numbers, then forgetting and forward
    transfer per task) and ``comparison.csv`` (every report's per-task table)."""
    per_task = [task_metrics(e, references) for e in exts]
    heads = [summary(e, t) for e, t in zip(exts, per_task, strict=True)]
    names = [f"{e.name} ({e.method})" for e in exts]
    rows = [("average success after the last stage", [h["average_success"] for h in heads]),
            ("mean forgetting", [h["mean_forgetting"] for h in heads]),
            ("mean forward transfer", [h["mean_forward_transfer"] for h in heads]),
            ("K after the last stage", [h["k"] for h in heads]),
            ("policy floats after the last stage", [h["policy_floats"] for h in heads])]
    for task in dict.fromkeys(t for frame in per_task for t in frame["task"]):
        for column, label in (("forgetting", "forgetting"), ("forward_transfer", "forward transfer")):
            values = [_plain(f.loc[f["task"] == task, column].iloc[0]) if task in set(f["task"])
                      else None for f in per_task]
            if any(v is not None for v in values) or column == "forgetting":
                rows.append((f"{label}: {short_name(task)}", values))
    lines = ["| metric | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 1)]
    lines += ["| " + label + " | " + " | ".join(_fmt(v) for v in values) + " |"
              for label, values in rows]
    md, csv = out / "comparison.md", out / "comparison.csv"
    md.write_text("\n".join(lines) + "\n")
    pd.concat(per_task, ignore_index=True).to_csv(csv, index=False)
    return [md, csv]
