"""The compositional matrix W drawn as a heatmap with its values (Figures 6 and 7 of the paper).

Rows are tasks and columns the K parameter groups, so the figure reads like W itself and
still fits MT50's 50 tasks. The colour scale is diverging and centred on 0.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from analysis import style
from analysis.loader import Checkpoint
from paco.figures import composition_size, draw_composition


def problem(variant: str) -> str | None:
    """Why a checkpoint's W is not worth drawing, or None."""
    if variant == "mtsac":
        return "an mtsac checkpoint has no learned composition (its W is the identity)"
    return None


def plot(tasks: list[str], composition: np.ndarray, stem: Path, title: str) -> list[Path]:
    """Write the heatmap of the T × K matrix as PNG and PDF; return the paths."""
    fig, ax = style.new_figure(*composition_size(tasks, composition.shape[1]))
    draw_composition(fig, ax, tasks, composition, title)
    return style.save(fig, stem)


def write(ck: Checkpoint, out: Path) -> list[Path]:
    """Figures 6/7 for one checkpoint: ``heatmap_<checkpoint>.{png,pdf}`` in ``out``."""
    return plot(ck.tasks, ck.composition, out / f"heatmap_{ck.name}", f"W: {ck.label}")
