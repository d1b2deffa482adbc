"""The tasks' compositional vectors projected to 2-D with PCA (Figure 8 of the paper).

Each task is one sample (its row w_τ of W), so tasks that the agent composes alike land close
together. The coordinates are written as CSV beside the figure, for checking and re-plotting.

After ``paco extend``, the tasks it learned are drawn apart from the base's (vermilion
diamonds, blue circles), with a legend. When it grew Φ, a new task's w is one-hot on a new
group, which is itself Φ composed at some old point: W's rows are then in different bases, and
the new task sits where its basis puts it, not where its policy is. Such tasks are hollow, and
a second panel projects every task's composed actor parameters θ_τ = Φ w_τ instead, one basis
for all.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.transforms import Bbox
from sklearn.decomposition import PCA
from torch import nn

from analysis import style
from analysis.loader import Checkpoint
from continual.growth import comp_layers
from paco.envs import short_name

# Label offsets tried around each point, in typographic points: right, left, above, below,
# the diagonals, then the same further out.
_OFFSETS = tuple(
    (sx * d, sy * d, ha, va)
    for d in (6, 14)
    for sx, sy, ha, va in ((1, 0, "left", "center"), (-1, 0, "right", "center"),
                           (0, 1, "center", "bottom"), (0, -1, "center", "top"),
                           (0.8, 0.8, "left", "bottom"), (-0.8, 0.8, "right", "bottom"),
                           (0.8, -0.8, "left", "top"), (-0.8, -0.8, "right", "top"))
)
_NEAR = 8  # the first _NEAR offsets sit next to the point; the others get a leader line
_PAD = 3.0  # pixels kept clear around each label


def problem(tasks: list[str], composition: np.ndarray) -> str | None:
    """Why W cannot be projected to 2-D, or None if it can."""
    if len(tasks) < 3:
        return f"PCA needs at least 3 tasks; this checkpoint has {len(tasks)}"
    if composition.shape[1] < 2:
        return f"PCA to 2-D needs at least 2 parameter groups; this checkpoint has K={composition.shape[1]}"
    return None


def pca_coords(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The T × 2 projection of the rows of ``samples`` and the fraction of variance each axis
    explains. An axis along which the rows do not vary (ratio 0, as when a grown task sits on
    an old one) gets coordinate 0 rather than rounding noise."""
    pca = PCA(n_components=2)
    with np.errstate(invalid="ignore", divide="ignore"):  # rows that do not vary at all: 0/0
        coords = pca.fit_transform(samples)
        ratio = np.nan_to_num(pca.explained_variance_ratio_)
    coords[:, ratio < 1e-12] = 0.0
    return coords, ratio


@torch.no_grad()
def composed_actor(actor: nn.Module, composition: torch.Tensor) -> np.ndarray:
    """θ_τ = Φ w_τ for every task: per row of W, the composed weight and bias of each of the
    actor's compositional layers, flattened and concatenated (T × parameters)."""
    parts = []
    for layer in comp_layers(actor):
        weight, bias = layer.compose(composition)
        parts += [weight.flatten(1), bias]
    return torch.cat(parts, dim=1).double().numpy()


@dataclass(frozen=True)
class TaskGroup:
    """One kind of task in the scatter: how its points look and what the legend calls it."""

    label: str
    marker: str
    colour: str
    filled: bool
    size: float


BASE_GROUP = TaskGroup("base task (trained by paco train)", "o", style.OKABE_ITO[0], True, 40)
NEW_GROUP = TaskGroup("new task (paco extend), w in the base's subspace", "D", style.OKABE_ITO[3],
                      True, 50)
GROWN_GROUP = TaskGroup("new task (paco extend), w on the groups it added", "D",
                        style.OKABE_ITO[3], False, 50)


def plot(tasks: list[str], composition: np.ndarray, stem: Path, title: str,
         new: np.ndarray | None = None, grown: np.ndarray | None = None,
         params: np.ndarray | None = None) -> list[Path]:
    """Write the labelled scatter (PNG, PDF) and its coordinates (CSV); return the paths.

    ``new`` (per task: did ``paco extend`` learn it?) marks those tasks apart from the base's,
    with a legend; the CSV gains a ``group`` column (base or new). With ``grown`` (per task:
    does its w use groups that ``paco extend`` added?) and ``params`` (`composed_actor`), a
    second panel projects the composed parameters; the CSV gains the columns ``grown``,
    ``theta_pc1`` and ``theta_pc2``.
    """
    fig, table = figure(tasks, composition, title, new, grown, params)
    csv = stem.with_name(stem.name + ".csv")
    csv.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(csv, index=False)
    return [*style.save(fig, stem), csv]


def figure(tasks: list[str], composition: np.ndarray, title: str,
           new: np.ndarray | None = None, grown: np.ndarray | None = None,
           params: np.ndarray | None = None) -> tuple[Figure, pd.DataFrame]:
    """The figure `plot` saves, and the table of its coordinates."""
    names = [short_name(t) for t in tasks]
    panels = [(composition, "w_τ: rows of W")]
    if params is not None:
        panels.append((params, "θ_τ = Φ w_τ: composed actor parameters"))
    projected = [pca_coords(samples) for samples, _ in panels]
    columns: dict[str, object] = {"task": names, "pc1": projected[0][0][:, 0],
                                  "pc2": projected[0][0][:, 1]}
    is_new = np.zeros(len(tasks), bool) if new is None else np.asarray(new, bool)
    is_grown = np.zeros(len(tasks), bool) if grown is None else np.asarray(grown, bool)
    if new is not None:
        columns["group"] = np.where(is_new, "new", "base")
    if params is not None:
        columns |= {"grown": grown, "theta_pc1": projected[1][0][:, 0],
                    "theta_pc2": projected[1][0][:, 1]}
    groups = [(BASE_GROUP, ~is_new), (NEW_GROUP, is_new & ~is_grown),
              (GROWN_GROUP, is_new & is_grown)]

    size = float(np.clip(np.sqrt(len(tasks) / 12), 1.0, 2.0))  # room for MT50's 50 labels
    fig, axes = style.new_panels(len(panels), 6.0 * size, 4.8 * size)
    for ax, (coords, ratio), (_, what) in zip(axes, projected, panels, strict=True):
        for group, members in groups:
            if members.any():
                ax.scatter(*coords[members].T, s=group.size, marker=group.marker,
                           color=group.colour, facecolors=None if group.filled else "none",
                           linewidths=1.5, zorder=3, label=group.label)
        ax.set_xlabel(f"PC1 ({100 * ratio[0]:.1f} % of variance)")
        ax.set_ylabel(f"PC2 ({100 * ratio[1]:.1f} % of variance)")
        ax.set_title(what if len(panels) > 1 else title)
        ax.grid(alpha=0.3)
        ax.margins(0.2)
        _place_labels(ax, coords, names)
    if is_new.any():
        axes[0].legend(loc="best", frameon=False, fontsize=8)
    if len(panels) > 1:
        fig.suptitle(title)
        fig.supxlabel("A hollow diamond's w is in the basis of the groups paco extend added, so "
                      "its place on the left says nothing about its policy; the right panel "
                      "compares the policies themselves, in one basis.", fontsize=8, color="0.35")
    return fig, pd.DataFrame(columns)


def _place_labels(ax: Axes, coords: np.ndarray, names: list[str]) -> None:
    """Put each name where it overlaps the fewest labels and points placed so far.

    The most crowded points are labelled first, so they get the nearest places; a label
    pushed further out gets a thin leader line to its point.
    """
    fig = ax.figure
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    pixels = ax.transData.transform(coords)
    taken = [Bbox.from_bounds(x - 4, y - 4, 8, 8) for x, y in pixels]
    frame = ax.get_window_extent(renderer)
    distances = np.linalg.norm(pixels[:, None] - pixels[None], axis=-1)
    for i in np.argsort(np.sort(distances, axis=1)[:, 1]):  # `problem` ensures ≥ 3 points
        best: tuple[float, int, Bbox] | None = None
        for j, (dx, dy, ha, va) in enumerate(_OFFSETS):
            text = ax.annotate(names[i], coords[i], xytext=(dx, dy), textcoords="offset points",
                               ha=ha, va=va, fontsize=9)
            box = text.get_window_extent(renderer).padded(_PAD)
            text.remove()
            cost = sum(_overlap(box, other) for other in taken)
            cost += box.width * box.height - _overlap(box, frame)  # outside the axes
            if best is None or cost < best[0]:
                best = (cost, j, box)
            if cost == 0:
                break
        assert best is not None
        _, j, box = best
        dx, dy, ha, va = _OFFSETS[j]
        leader = {"arrowstyle": "-", "color": "0.55", "lw": 0.6, "shrinkA": 0, "shrinkB": 4}
        ax.annotate(names[i], coords[i], xytext=(dx, dy), textcoords="offset points", ha=ha,
                    va=va, fontsize=9, arrowprops=leader if j >= _NEAR else None)
        taken.append(box)


def _overlap(a: Bbox, b: Bbox) -> float:
    w = min(a.x1, b.x1) - max(a.x0, b.x0)
    h = min(a.y1, b.y1) - max(a.y0, b.y0)
    return max(w, 0.0) * max(h, 0.0)


def write(ck: Checkpoint, out: Path) -> list[Path]:
    """Figure 8 for one checkpoint: ``pca_<checkpoint>.{png,pdf,csv}`` in ``out``. For an
    extended run, the tasks ``paco extend`` learned are marked apart from the base's; if it
    grew Φ, the θ panel is drawn beside."""
    w = ck.composition
    stem = out / f"pca_{ck.name}"
    if not ck.extensions:
        return plot(ck.tasks, w, stem, f"PCA of W: {ck.label}")
    new = np.isin(ck.tasks, ck.new_tasks)
    grown_columns = list(ck.grown_groups)
    if not grown_columns:
        return plot(ck.tasks, w, stem, f"PCA of W: {ck.label}", new)
    grown = (w[:, grown_columns] != 0).any(axis=1)
    params = composed_actor(ck.policy.agent.actor, ck.policy.composition)
    return plot(ck.tasks, w, stem, f"PCA: {ck.label}", new, grown, params)
