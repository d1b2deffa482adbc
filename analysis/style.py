"""One look for every figure: headless Agg backend, readable fonts, colour-blind-safe colours.

Importing this module selects the Agg backend before pyplot loads, so no view ever needs a
display. `save` writes each figure as PNG (for screens) and PDF (for papers).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg", force=True)

import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
from matplotlib.figure import Figure  # noqa: E402

OKABE_ITO = (
    "#0072B2",  # blue
    "#E69F00",  # orange
    "#009E73",  # bluish green
    "#D55E00",  # vermillion
    "#CC79A7",  # reddish purple
    "#56B4E9",  # sky blue
    "#000000",  # black
    "#F0E442",  # yellow (last: faint on white)
)
"""Okabe & Ito's palette, distinguishable under the common colour-vision deficiencies."""

MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
"""One marker per colour, so lines stay apart in greyscale too."""

SEQUENTIAL = "cividis"
"""For success rates: perceptually uniform and colour-blind safe."""

plt.rcParams.update({
    "font.size": 11,
    "axes.titlesize": 12,
    "axes.labelsize": 11,
    "legend.fontsize": 9,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "axes.prop_cycle": matplotlib.cycler(color=OKABE_ITO),
    "axes.spines.top": False,
    "axes.spines.right": False,
    "savefig.bbox": "tight",
    "pdf.fonttype": 42,  # TrueType in PDFs, so text stays editable and searchable
})


def new_figure(width: float, height: float) -> tuple[Figure, plt.Axes]:
    """A figure with one axes, ``width`` × ``height`` inches."""
    fig, ax = plt.subplots(figsize=(width, height), layout="constrained")
    return fig, ax


def new_panels(count: int, width: float, height: float,
               columns: int = 2) -> tuple[Figure, list[plt.Axes]]:
    """A figure with ``count`` axes of ``width`` × ``height`` inches each, ``columns`` to a
    row; the grid's spare cells are hidden."""
    columns = min(columns, count)
    rows = -(-count // columns)
    fig, grid = plt.subplots(rows, columns, figsize=(width * columns, height * rows),
                             layout="constrained", squeeze=False)
    axes = list(grid.flat)
    for spare in axes[count:]:
        spare.set_visible(False)
    return fig, axes[:count]


def save(fig: Figure, stem: Path) -> list[Path]:
    """Write ``stem.png`` and ``stem.pdf``, close the figure, and return both paths."""
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = [stem.with_name(stem.name + ".png"), stem.with_name(stem.name + ".pdf")]
    fig.savefig(paths[0], dpi=200)
    fig.savefig(paths[1])
    plt.close(fig)
    return paths


def format_steps(steps: float) -> str:
    """Env steps for labels: ``400``, ``24k``, ``1M``, ``2.5M``."""
    for size, unit in ((1e9, "B"), (1e6, "M"), (1e3, "k")):
        if abs(steps) >= size:
            return f"{steps / size:.3g}{unit}"
    return f"{steps:.0f}"
