"""Mean success against env steps with a ± one-std band over seeds (Figure 5 of the paper).

One figure per setting, one line per method (variant and K). Seeds are averaged where they
all have evaluations: each run is linearly interpolated onto the union of their evaluation
steps, up to the shortest run's last one. The band is the sample std (ddof = 1).

For settings of up to `PER_TASK_LIMIT` tasks, a second figure shows which task succeeds:
one panel per method, one line per task (the run's own values for a single seed).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter

from analysis import style
from analysis.loader import Run, Setting, group_runs
from analysis.tables import method_rows
from paco.envs import short_name
from paco.run_folder import METRICS_FILE

PER_TASK_LIMIT = 10
"""Per-task curves are drawn for settings of at most this many tasks (MT10, not MT50: 50
lines in one panel cannot be told apart)."""


def mean_curve(runs: list[Run], column: str = "mean_success") -> tuple[np.ndarray, np.ndarray,
                                                                      np.ndarray]:
    """(env steps, mean %, sample std %) of a success ``column`` over the runs; std is NaN
    for one run."""
    end = min(r.final_env_steps for r in runs)
    steps = np.unique(np.concatenate([r.metrics["env_steps"].to_numpy() for r in runs]))
    steps = steps[steps <= end]
    curves = np.stack([
        np.interp(steps, r.metrics["env_steps"], 100.0 * r.metrics[column]) for r in runs
    ])
    std = curves.std(axis=0, ddof=1) if len(runs) > 1 else np.full(len(steps), np.nan)
    return steps.astype(float), curves.mean(axis=0), std


def draw(ax: Axes, steps: np.ndarray, mean: np.ndarray, std: np.ndarray, label: str, i: int,
         band_alpha: float = 0.2) -> None:
    """One method: line with markers, and its ± std band where there is one."""
    colour = style.OKABE_ITO[i % len(style.OKABE_ITO)]
    dashes = "-" if i < len(style.OKABE_ITO) else "--"  # the colours come round again
    ax.plot(steps, mean, color=colour, marker=style.MARKERS[i % len(style.MARKERS)],
            markersize=4, linewidth=1.8, linestyle=dashes, label=label)
    ok = ~np.isnan(std)
    if ok.any():  # the band is clipped to the possible range, 0-100 %
        ax.fill_between(steps[ok], np.clip(mean - std, 0, 100)[ok], np.clip(mean + std, 0, 100)[ok],
                        color=colour, alpha=band_alpha, linewidth=0)


def finish(ax: Axes, title: str, legend: bool = True) -> None:
    """Shared axes: success in % from 0 to 100, env steps as 1M, 2M ..."""
    ax.set_xlabel("total env steps")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-2, 102)
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: style.format_steps(x)))
    ax.grid(alpha=0.3)
    ax.set_title(title)
    if legend:
        ax.legend(loc="best", frameon=False)


def _method_label(method: str, k: int | None, members: list[Run]) -> str:
    """``PaCo (K=5), 3 seeds``."""
    name = method if k is None else f"{method} (K={k})"
    return f"{name}, {len(members)} seed{'s' if len(members) > 1 else ''}"


def _over_seeds(methods: dict, phrase: str) -> str:
    """``phrase`` filled with what the curves average over; empty when every method has one
    seed (a single run's values, no mean and no band)."""
    counts = sorted({len(members) for members in methods.values()})
    if counts == [1]:
        return ""
    seeds = f"{counts[0]} seeds" if len(counts) == 1 else f"{counts[0]}-{counts[-1]} seeds"
    return phrase.format(seeds)


def per_task_figure(setting: Setting, group: list[Run]) -> Figure:
    """One panel per method, one line per task: success (%, mean over seeds) against env
    steps, tasks in the first run's order."""
    methods = method_rows(group)
    fig, axes = style.new_panels(len(methods), 6.4, 4.2)
    for ax, ((method, k), members) in zip(axes, methods.items(), strict=True):
        for i, task in enumerate(members[0].tasks):
            steps, mean, _ = mean_curve(members, f"success_{task}")
            draw(ax, steps, mean, np.full(len(steps), np.nan), short_name(task), i)  # no band
        finish(ax, _method_label(method, k, members), legend=False)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside right center", frameon=False)
    fig.suptitle(f"{setting.label}: success per task" + _over_seeds(methods, " (mean over {})"))
    return fig


def _per_task_problem(setting: Setting, group: list[Run]) -> str | None:
    """Why the setting gets no per-task figure, or None."""
    if len(setting.tasks) > PER_TASK_LIMIT:
        return (f"{setting.label} has {len(setting.tasks)} tasks; per-task curves are drawn "
                f"for up to {PER_TASK_LIMIT}")
    for run in group:
        for task in run.tasks:
            column = run.metrics.get(f"success_{task}")
            if column is None or not np.isfinite(pd.to_numeric(column, errors="coerce")).all():
                return f"{run.path / METRICS_FILE} has no success_{task} column of numbers"
    return None


def write(runs: list[Run], out: Path) -> list[Path]:
    """``curves_<setting>.{png,pdf}`` in ``out``, one per setting, and for small task sets
    ``task_curves_<setting>.{png,pdf}`` beside it."""
    paths = []
    for setting, group in group_runs(runs).items():
        fig, ax = style.new_figure(6.4, 4.2)
        for i, ((method, k), members) in enumerate(method_rows(group).items()):
            draw(ax, *mean_curve(members), _method_label(method, k, members), i)
        spread = _over_seeds(method_rows(group), "\nmean ± sample std over {}")
        finish(ax, setting.label + spread)
        paths += style.save(fig, out / f"curves_{setting.slug}")
        reason = _per_task_problem(setting, group)
        if reason:
            print(f"note: --curves draws the mean only: {reason}", file=sys.stderr)
        else:
            paths += style.save(per_task_figure(setting, group), out / f"task_curves_{setting.slug}")
    return paths
