"""The composition table W as a heatmap: drawn on any matplotlib figure, or rendered to pixels.

`paco analyze --heatmap` draws it on its own figures; training logs it as an image at each
evaluation. Rendering here uses matplotlib's Agg canvas on a bare `Figure`, without pyplot,
so training never changes the matplotlib backend of the process it runs in.
"""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from paco.task_names import short_name

DIVERGING = "RdBu_r"
"""For signed values around 0 (compositional vectors): blue < 0 < red."""


def composition_size(tasks: list[str], k: int) -> tuple[float, float]:
    """Width and height in inches that fit W's values and the task names."""
    return 1.8 + 0.75 * k + 0.07 * max(map(len, tasks)), 1.2 + 0.36 * len(tasks)


def draw_composition(fig: Figure, ax: Axes, tasks: list[str], composition: np.ndarray,
                     title: str) -> None:
    """W on ``ax``, tasks × groups, with its values printed and a colour bar centred on 0."""
    k = composition.shape[1]
    limit = float(np.abs(composition).max()) or 1.0
    image = ax.imshow(composition, cmap=DIVERGING, vmin=-limit, vmax=limit, aspect="auto")
    ax.set_xticks(range(k), [f"$w_{{{i + 1}}}$" for i in range(k)])
    ax.set_yticks(range(len(tasks)), [short_name(t) for t in tasks])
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


def composition_image(tasks: list[str], composition: np.ndarray, title: str) -> np.ndarray:
    """The heatmap of W as RGB pixels (height, width, 3), uint8."""
    fig = Figure(figsize=composition_size(tasks, composition.shape[1]), dpi=100,
                 layout="constrained")
    canvas = FigureCanvasAgg(fig)
    draw_composition(fig, fig.add_subplot(), tasks, composition, title)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
