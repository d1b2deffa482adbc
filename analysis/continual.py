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

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.patches import Rectangle
from matplotlib.ticker import FuncFormatter

from analysis import style
from analysis.loader import Extension
from continual.report import Curve
from paco.envs import short_name

_DECISIONS = {  # how each stage decision is drawn: marker, colour, filled, legend text
    "grown": ("^", style.OKABE_ITO[3], True, "Φ grown"),
    "subspace": ("o", style.OKABE_ITO[0], False, "solved in Φ's subspace"),
    "subspace-below-threshold": ("X", style.OKABE_ITO[6], True, "kept in the subspace, unsolved"),
    "finetuned": ("D", style.OKABE_ITO[5], True, "fine-tuned (nothing protected)"),
}


def forgetting(ext: Extension, stem: Path) -> list[Path]:
    """The stages × tasks success heatmap (PNG, PDF) and its values as CSV."""
    tasks = [short_name(t) for t in ext.tasks]
    labels = [short_name(s) for s in ext.stage_labels]
    percent = 100.0 * ext.success
    csv = stem.with_name(stem.name + ".csv")
    csv.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(percent, index=pd.Index(ext.stage_labels, name="after_stage"),
                 columns=ext.tasks).to_csv(csv, float_format="%.1f")

    fig, ax = style.new_figure(1.8 + 0.8 * len(tasks), 1.4 + 0.45 * len(labels))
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
    ax.set_title("Forgetting matrix: success (%) on each task")
    fig.colorbar(image, ax=ax, shrink=0.8, label="success (%)")
    return [*style.save(fig, stem), csv]


def groups(ext: Extension, stem: Path) -> list[Path]:
    """K before the first stage and after each one, marked by each stage's decision."""
    k = [ext.stages[0].num_groups_before] + [s.num_groups_after for s in ext.stages]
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
        end = max([*steps, ext.budget])
        ref = [p for p in references.get(stage.task, []) if p[0] <= end]
        if ref:
            ax.plot([p[0] for p in ref], [100 * p[1] for p in ref], linestyle="--", marker=".",
                    color=style.OKABE_ITO[1], label="from scratch")
        if stage.growth_start is not None:
            ax.axvline(stage.growth_start, color=style.OKABE_ITO[3], linestyle=":",
                       label=f"Φ grew (K {stage.num_groups_before} → {stage.num_groups_after})")
        ax.set_ylim(-5, 105)
        ax.set_xlabel("learning env steps in the stage")
        ax.set_ylabel("success (%)")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: style.format_steps(x)))
        ax.grid(alpha=0.3)
        ax.set_title(short_name(stage.task))
        ax.legend(loc="best", frameon=False, fontsize="small")
    fig.suptitle("New tasks: success while learning")
    return style.save(fig, stem)


def write(ext: Extension, out: Path, references: dict[str, Curve] | None = None) -> list[Path]:
    """``forgetting.{png,pdf,csv}``, ``groups.{png,pdf}`` and ``new_tasks.{png,pdf}`` in
    ``out``; ``references`` maps a new task to its from-scratch success curve."""
    return [*forgetting(ext, out / "forgetting"), *groups(ext, out / "groups"),
            *new_tasks(ext, references or {}, out / "new_tasks")]
