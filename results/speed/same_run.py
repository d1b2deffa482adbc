"""Whether two run folders trained the same: metrics.csv equal apart from its timing columns,
and every checkpoint's tensors bit for bit equal. Usage: python same_run.py RUN_A RUN_B"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import torch

from paco.checkpoint import read_checkpoint

TIMING = ("seconds_", "steps_per_s", "interval_steps_per_s", "peak_rss_mib")


def metrics_rows(run: Path) -> list[dict[str, str]]:
    """metrics.csv's rows without the columns that time the run."""
    with open(run / "metrics.csv") as f:
        return [{k: v for k, v in row.items() if not k.startswith(TIMING)} for row in csv.DictReader(f)]


def tensors(obj: object, prefix: str = "") -> dict[str, torch.Tensor]:
    """Every tensor in a checkpoint payload, by its path."""
    if isinstance(obj, torch.Tensor):
        return {prefix: obj}
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list | tuple) else []
    found: dict[str, torch.Tensor] = {}
    for key, value in items:
        found |= tensors(value, f"{prefix}/{key}")
    return found


def differences(a: Path, b: Path) -> list[str]:
    problems = []
    if metrics_rows(a) != metrics_rows(b):
        problems.append("metrics.csv differs")
    names = sorted(p.relative_to(a) for p in a.rglob("*.ckpt"))
    if names != sorted(p.relative_to(b) for p in b.rglob("*.ckpt")):
        problems.append("the checkpoint files differ")
    for name in names:
        ta = tensors(read_checkpoint(a / name))
        tb = tensors(read_checkpoint(b / name))
        if ta.keys() != tb.keys():
            problems.append(f"{name}: tensor names differ")
            continue
        problems += [f"{name}: {k} differs" for k in ta if not torch.equal(ta[k], tb[k])]
    if not names:
        problems.append("no checkpoints")
    return problems


if __name__ == "__main__":
    run_a, run_b = map(Path, sys.argv[1:3])
    found = differences(run_a, run_b)
    ckpts = len(list(run_a.rglob("*.ckpt")))
    print("\n".join(found) or f"same: metrics.csv ({len(metrics_rows(run_a))} rows) and {ckpts} checkpoints")
    sys.exit(1 if found else 0)
