"""The compositional matrix W drawn as a heatmap with its values (Figures 6 and 7 of the paper).

Rows are tasks and columns the K parameter groups, so the figure reads like W itself and
still fits MT50's 50 tasks. The colour scale is diverging and centred on 0.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from analysis import style
from analysis.loader import Checkpoint
from paco.envs import short_name


def problem(variant: str) -> str | None:
    """Why a checkpoint's W is not worth drawing, or None."""
    if variant == "mtsac":
        return "an mtsac checkpoint has no learned composition (its W is the identity)"
    return None


def plot(tasks: list[str], composition: np.ndarray, stem: Path, title: str) -> list[Path]:
    """Write the heatmap of the T × K matrix as PNG and PDF; return the paths."""
    num_tasks, k = composition.shape
    limit = float(np.abs(composition).max()) or 1.0
    fig, ax = style.new_figure(1.8 + 0.75 * k + 0.07 * max(map(len, tasks)), 1.2 + 0.36 * num_tasks)
    image = ax.imshow(composition, cmap=style.DIVERGING, vmin=-limit, vmax=limit, aspect="auto")
    ax.set_xticks(range(k), [f"$w_{{{i + 1}}}$" for i in range(k)])
    ax.set_yticks(range(num_tasks), [short_name(t) for t in tasks])
    ax.tick_params(length=0)
    for spine in ax.spines.values():
        spine.set_visible(False)
    fontsize = 9 if k <= 10 else 7
    for (i, j), value in np.ndenumerate(composition):
        colour = "white" if abs(value) > 0.6 * limit else "black"
        ax.text(j, i, f"{value:.2f}", ha="center", va="center", color=colour, fontsize=fontsize)
    ax.set_xlabel("parameter group")
    ax.set_title(title)
    fig.colorbar(image, ax=ax, shrink=0.8, label="weight")
    return style.save(fig, stem)


def write(ck: Checkpoint, out: Path) -> list[Path]:
    """Figures 6/7 for one checkpoint: ``heatmap_<checkpoint>.{png,pdf}`` in ``out``."""
    return plot(ck.tasks, ck.composition, out / f"heatmap_{ck.name}", f"W: {ck.label}")
