"""Same seed, same results, before and after a refactoring: run the same short commands from two
commits' worktrees and compare what they wrote, bit for bit.

Compared: every tensor of every checkpoint; metrics.csv without its timing columns; and in
extension.json each stage's decision, K, curve points, success and old-task check. Versions,
paths and wall times are left out (they name the commit, the folder and the load). The
recipes of `paco extend` are given as the old commit's flags and as the new commit's
``--recipe NAME``. Run from the repository root::

    python results/architecture/same_results.py --before 2628480 --after HEAD \
        --out results/architecture/same_results.csv
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

from paco.checkpoint import read_checkpoint

OLD_RECIPE_FLAGS = {  # (search_start, grow_init, grow_alpha, grow_critic, grow_w, patience)
    "best-point": None,  # the default: no flags
    "fresh": ("fresh", "fresh", "reset", "search", "learned", 5000),
    "best": ("fresh", "best", "search", "search", "learned", 0),
    "fresh-fixed-w": ("fresh", "fresh", "reset", "search", "one-hot", 5000),
    "best-reset": ("fresh", "best", "reset", "search", "learned", 5000),
    "best-shared": ("fresh", "best", "search", "shared", "one-hot", 5000),
    "keep": ("candidate", "best", "search", "search", "one-hot", 5000),
    "scratch": ("fresh", "fresh", "reset", "fresh", "one-hot", 5000),
}
QUIET = ["--no-progress", "--no-tensorboard"]
SHORT_EXTEND = ["--checkpoint", "quick", "--search-steps", "1000", "--grow-steps", "1000",
                "--eval-every", "500", "--eval-episodes", "1", "--seed", "0", *QUIET]
TIMING = ("steps_per_s", "interval_steps_per_s", "peak_rss_mib")


def cases() -> dict[str, tuple[list[str], list[str]]]:
    """Each case's command (after ``paco``) on the old commit and on the new one; {out} is the
    run folder."""
    out = {
        "train smoke": (["train", "--preset", "smoke", "--seed", "0", "--run-dir", "{out}", *QUIET],) * 2,
        "train quick 6k": (["train", "--preset", "quick", "--steps", "6000", "--eval-every", "3000",
                            "--seed", "0", "--run-dir", "{out}", *QUIET],) * 2,
        "extend search (drawer-close)": (["extend", "--new-task", "drawer-close-v3", *SHORT_EXTEND,
                                          "--out", "{out}"],) * 2,
    }
    for recipe, flags in OLD_RECIPE_FLAGS.items():
        grow = ["extend", "--new-task", "door-close-v3", *SHORT_EXTEND, "--out", "{out}"]
        old = [] if flags is None else [
            "--search-start", flags[0], "--grow-init", flags[1], "--grow-alpha", flags[2],
            "--grow-critic", flags[3], "--grow-w", flags[4], "--search-patience", str(flags[5])]
        out[f"extend growth, recipe {recipe}"] = (grow + old, grow + ["--recipe", recipe])
    return out


def run(tree: Path, args: list[str], folder: Path) -> None:
    cmd = [sys.executable, "-m", "paco.cli", *(str(folder) if a == "{out}" else a for a in args)]
    done = subprocess.run(cmd, cwd=tree, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"failed in {tree}: {' '.join(cmd)}\n{done.stderr[-2000:]}")


def tensors(folder: Path) -> dict[str, torch.Tensor]:
    flat = {}

    def walk(obj: object, where: str) -> None:
        if isinstance(obj, torch.Tensor):
            flat[where] = obj
        elif isinstance(obj, dict):
            for k, v in obj.items():
                walk(v, f"{where}.{k}")
        elif isinstance(obj, list | tuple):
            for i, v in enumerate(obj):
                walk(v, f"{where}[{i}]")

    for file in sorted((folder / "checkpoints").glob("*.ckpt")):
        walk(read_checkpoint(file), file.name)
    return flat


def metrics(folder: Path) -> list[dict[str, str]]:
    if not (folder / "metrics.csv").exists():
        return []
    with open(folder / "metrics.csv", newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING and not k.startswith("seconds_")}
                for r in csv.DictReader(f)]


def stages(folder: Path) -> list[dict]:
    if not (folder / "extension.json").exists():
        return []
    keep = ("task", "decision", "k_before", "k_after", "success", "steps", "updates")
    out = []
    for s in json.loads((folder / "extension.json").read_text())["stages"]:
        curve = s["search"]["curve"] + (s["growth"]["curve"] if s["growth"] else [])
        out.append({k: s[k] for k in keep} | {"curve": curve, "old_tasks": s["old_tasks"]})
    return out


def same(a: Path, b: Path) -> tuple[bool, str]:
    ta, tb = tensors(a), tensors(b)
    if ta.keys() != tb.keys():
        return False, f"checkpoint contents differ: {sorted(ta.keys() ^ tb.keys())[:3]}"
    unequal = [k for k in ta if not torch.equal(ta[k], tb[k])]
    if unequal:
        return False, f"{len(unequal)} tensors differ, e.g. {unequal[0]}"
    if metrics(a) != metrics(b):
        return False, "metrics.csv differs"
    if stages(a) != stages(b):
        return False, "extension.json's stages differ"
    return True, f"{len(ta)} tensors, {len(metrics(a))} metrics rows, {len(stages(a))} stages equal"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", required=True)
    p.add_argument("--after", default="HEAD")
    p.add_argument("--out", type=Path, required=True, help="the CSV of the comparison")
    a = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        trees = {}
        for side, rev in (("before", a.before), ("after", a.after)):
            trees[side] = Path(tmp) / side
            subprocess.run(["git", "worktree", "add", "--detach", str(trees[side]), rev], check=True,
                           capture_output=True)
        try:
            commits = {s: subprocess.run(["git", "-C", str(t), "rev-parse", "--short", "HEAD"],
                                         capture_output=True, text=True).stdout.strip()
                       for s, t in trees.items()}
            for name, (old, new) in cases().items():
                folders = {s: Path(tmp) / f"{s}-{len(rows)}" for s in trees}
                run(trees["before"], old, folders["before"])
                run(trees["after"], new, folders["after"])
                ok, detail = same(folders["before"], folders["after"])
                rows.append({"case": name, "before": commits["before"], "after": commits["after"],
                             "identical": ok, "detail": detail})
                print(f"{name}: {'identical' if ok else 'DIFFERENT'} ({detail})", flush=True)
        finally:
            for t in trees.values():
                subprocess.run(["git", "worktree", "remove", "--force", str(t)], capture_output=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    with open(a.out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


if __name__ == "__main__":
    main()
