"""Mean success against env steps with a ± one-std band over seeds (Figure 5 of the paper).

One figure per setting, one line per method (variant and K). Seeds are averaged where they
all have evaluations: each run is linearly interpolated onto the union of their evaluation
steps, up to the shortest run's last one. The band is the sample std (ddof = 1).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.ticker import FuncFormatter

from analysis import style
from analysis.loader import Run, group_runs
from analysis.tables import method_rows


def mean_curve(runs: list[Run]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(env steps, mean success %, sample std %) over the runs; std is NaN for one run."""
    end = min(r.final_env_steps for r in runs)
    steps = np.unique(np.concatenate([r.metrics["env_steps"].to_numpy() for r in runs]))
    steps = steps[steps <= end]
    curves = np.stack([
        np.interp(steps, r.metrics["env_steps"], 100.0 * r.metrics["mean_success"]) for r in runs
    ])
    std = curves.std(axis=0, ddof=1) if len(runs) > 1 else np.full(len(steps), np.nan)
    return steps.astype(float), curves.mean(axis=0), std


def draw(ax: Axes, steps: np.ndarray, mean: np.ndarray, std: np.ndarray, label: str, i: int,
         band_alpha: float = 0.2) -> None:
    """One method: line with markers, and its ± std band where there is one."""
    colour = style.OKABE_ITO[i % len(style.OKABE_ITO)]
    ax.plot(steps, mean, color=colour, marker=style.MARKERS[i % len(style.MARKERS)],
            markersize=4, linewidth=1.8, label=label)
    ok = ~np.isnan(std)
    if ok.any():  # the band is clipped to the possible range, 0-100 %
        ax.fill_between(steps[ok], np.clip(mean - std, 0, 100)[ok], np.clip(mean + std, 0, 100)[ok],
                        color=colour, alpha=band_alpha, linewidth=0)


def finish(ax: Axes, title: str) -> None:
    """Shared axes: success in % from 0 to 100, env steps as 1M, 2M ..."""
    ax.set_xlabel("total env steps")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-2, 102)
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: style.format_steps(x)))
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(loc="best", frameon=False)


def write(runs: list[Run], out: Path) -> list[Path]:
    """``curves_<setting>.{png,pdf}`` in ``out``, one per setting."""
    paths = []
    for setting, group in group_runs(runs).items():
        fig, ax = style.new_figure(6.4, 4.2)
        for i, ((method, k), members) in enumerate(method_rows(group).items()):
            name = method if k is None else f"{method} (K={k})"
            seeds = f"{len(members)} seed{'s' if len(members) > 1 else ''}"
            draw(ax, *mean_curve(members), f"{name}, {seeds}", i)
        finish(ax, f"{setting.label}\nmean ± sample std over seeds")
        paths += style.save(fig, out / f"curves_{setting.slug}")
    return paths
