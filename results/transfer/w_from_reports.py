"""Redraw section 1's and 2's W figures from the w vectors their extension reports recorded.

The run folders behind ``base-heatmap.png``, ``base-pca.png`` and ``window-open-heatmap.png``
did not survive their machine, and the first drawings carried wrong titles ("W: tmp", and a
window-open row labelled with the stage's last step). The reports still hold every w the
figures show: each base task's w is a scored candidate of the search, and the window-open
row is the growth curve's best evaluated point (restored at the end of the stage).

    python results/transfer/w_from_reports.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from analysis import heatmap, pca
from continual.record import CurvePoint, ExtensionRecord, StageRecord, read_record

HERE = Path(__file__).parent
BASE_RUN = "tD-ent4-rs1-ep500 at 570,000 env steps"


def base_w(report: ExtensionRecord) -> tuple[list[str], np.ndarray]:
    """The base's tasks and W, read from the first stage's scored candidates."""
    by_name = {c.name: c.w for c in report.stages[0].search.candidates}
    tasks = list(report.base_tasks)
    return tasks, np.array([by_name[f"w of {t}"] for t in tasks])


def best_point(stage: StageRecord) -> CurvePoint:
    """The growth curve's best point, as the stage restores it: success, then return."""
    assert stage.growth is not None, "the stage did not grow"
    return max(stage.growth.curve, key=lambda p: (p.success, p.ret))


def main() -> None:
    drawer = read_record(HERE / "drawer-close-extension.json")
    tasks, w = base_w(drawer)
    source = "(the w recorded in drawer-close-extension.json)"
    heatmap.plot(tasks, w, HERE / "base-heatmap", f"W: {BASE_RUN}\n{source}")
    pca.plot(tasks, w, HERE / "base-pca", f"PCA of W: {BASE_RUN}\n{source}")

    window = read_record(HERE / "window-open-extension.json")
    tasks, w = base_w(window)
    stage = window.stages[0]
    best = best_point(stage)
    assert stage.growth and best.ret == stage.growth.best.ret, "not the point the stage kept"
    grown = np.vstack([np.pad(w, ((0, 0), (0, stage.k_after - stage.k_before))), best.w])
    title = (f"W: ext-window-open-100k, K {stage.k_before} → {stage.k_after}\n"
             f"window-open row: its best point, stage step {best.steps:,} "
             f"(success {best.success:.2f}, restored)")
    heatmap.plot([*tasks, stage.task], grown, HERE / "window-open-heatmap", title)
    for stem in ("base-heatmap", "base-pca", "window-open-heatmap"):
        (HERE / f"{stem}.pdf").unlink()
    (HERE / "base-pca.csv").unlink()


if __name__ == "__main__":
    main()
