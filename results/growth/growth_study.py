"""The growth study: how fast ``paco extend`` learns a new task that the subspace does not hold,
with each growth recipe, against the same task learned from scratch.

For each task it trains from-scratch references (one-task ``paco train`` runs with the
extension's SAC settings: the one-hot MLP, batch 384 / 3 = 128, the base's preset, goals,
episode length and target entropy; one per
``--reference-seeds``, and forward transfer is against their mean curve), then runs
``paco extend`` on the shipped base with each recipe and seed, on the same evaluation grid and
budget (``--search-steps`` + ``--grow-steps`` = ``--steps``). It writes one CSV row per run and
a markdown table (recipe × task: steps to first success ≥ 0.8, and forward transfer, mean ±
std over seeds).

Every run is a normal run folder under ``--runs``; a finished one is skipped, so an interrupted
study continues where it stopped (an extension that did not finish is started again). The
records of each finished run (``config.json``, ``metrics.csv``, ``extension.json``; no
checkpoint) are copied to ``--out``/runs, and a study on a fresh checkout takes them from
there, so it continues across machines. Run from the repository root, one study at a time
(each run uses one core)::

    python results/growth/growth_study.py --tasks drawer-close-v3,plate-slide-v3 --seeds 0,1

``--recipes`` picks among `continual.options.RECIPES` (``paco extend --recipe``; the study's
names are theirs, ``best-shared-p10k`` being the default's); ``--dry-run`` prints the
commands; ``--report-only`` runs nothing and reports (and keeps the records of) the runs that
have finished.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

from continual.options import RECIPES
from continual.record import read_record
from continual.report import Curve, forward_transfer, mean_curve, reference_curve, steps_to

THRESHOLD = 0.8


class NotRun(Exception):
    """A run that ``--report-only`` would have had to start."""


def run(cmd: list[str], log: Path, a: argparse.Namespace) -> None:
    if a.report_only:
        raise NotRun
    print("$ " + " ".join(cmd), flush=True)
    if a.dry_run:
        return
    with open(log, "w") as f:
        if subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode != 0:
            sys.exit(f"failed: {' '.join(cmd)} (see {log})")


RECORDS = ("config.json", "metrics.csv", "extension.json")
"""What a finished run keeps in ``--out``/runs: enough to report it, and to skip it."""


def keep_records(folder: Path, a: argparse.Namespace) -> None:
    """Copy a finished run's records to ``--out``/runs (the study's memory across machines)."""
    kept = a.out / "runs" / folder.name
    kept.mkdir(parents=True, exist_ok=True)
    for name in RECORDS:
        if (folder / name).exists():
            shutil.copy2(folder / name, kept / name)


def restore_records(folder: Path, a: argparse.Namespace) -> None:
    """Bring back the records of a run finished on another machine, if ``--runs`` lacks it."""
    kept = a.out / "runs" / folder.name
    if kept.is_dir() and not folder.exists():
        shutil.copytree(kept, folder)


def base_settings(base: str) -> list[str]:
    """The base's settings that its extensions learn with and its preset may lack (goals,
    episode length, target entropy), as options for the references, so that both sides of
    the forward transfer learn the same task with the same SAC."""
    from paco.bases import load_checkpoint, named
    from paco.config import from_dict

    cfg = from_dict(load_checkpoint(named(base))[0]["config"])
    return ["--goals", cfg.env.goals, "--episode-length", str(cfg.env.episode_length),
            "--set", f"agent.target_entropy={cfg.agent.target_entropy}"]


def reference(task: str, seed: int, a: argparse.Namespace) -> Path:
    """The from-scratch run of ``task``; trained (or continued) unless it is finished."""
    folder = a.runs / f"ref-{task}-s{seed}"
    restore_records(folder, a)
    metrics = folder / "metrics.csv"
    if metrics.exists():
        with open(metrics, newline="") as f:
            if any(int(float(r["env_steps"])) >= a.steps for r in csv.DictReader(f)):
                keep_records(folder, a)
                return folder
    if (folder / "config.json").exists():
        cmd = ["paco", "train", "--resume", str(folder), "--steps", str(a.steps), "--no-progress"]
    else:
        cmd = ["paco", "train", "--preset", a.preset, "--tasks", task, "--variant", "mtsac",
               "--set", "agent.batch_size=128", *base_settings(a.base), "--steps", str(a.steps),
               "--eval-every",
               str(a.eval_every), "--seed", str(seed), "--no-progress", "--no-tensorboard",
               "--run-dir", str(folder)]
    run(cmd, a.runs / f"ref-{task}-s{seed}.log", a)
    if not a.dry_run:
        keep_records(folder, a)
    return folder


def extension(task: str, recipe: str, seed: int, ref: Path, a: argparse.Namespace) -> Path:
    """The extension of the base by ``task`` with ``recipe``; run unless it finished."""
    folder = a.runs / f"{recipe}-{task}-s{seed}"
    restore_records(folder, a)
    if (folder / "extension.json").exists():
        return folder
    shutil.rmtree(folder, ignore_errors=True)  # an extension that stopped part-way restarts
    cmd = ["paco", "extend", "--checkpoint", a.base, "--new-task", task, "--seed", str(seed),
           "--search-steps", str(a.search_steps), "--grow-steps", str(a.steps - a.search_steps),
           "--eval-every", str(a.eval_every), "--reference", str(ref), "--out", str(folder),
           "--no-progress", "--no-tensorboard", "--recipe", recipe]
    run(cmd, a.runs / f"{recipe}-{task}-s{seed}.log", a)
    if not a.dry_run:
        keep_records(folder, a)
    return folder


def row(task: str, recipe: str, seed: int, folder: Path, refs: list[Curve], budget: int) -> dict:
    stage = read_record(folder / "extension.json").stages[0]
    curve: Curve = stage.curve
    return {"task": task, "recipe": recipe, "seed": seed, "decision": stage.decision,
            "search_steps": stage.search.steps,
            "steps_to_0.8": steps_to(curve, THRESHOLD),
            "scratch_steps_to_0.8": " ".join(str(steps_to(r, THRESHOLD)) for r in refs),
            "reference_seeds": len(refs),
            "forward_transfer": forward_transfer(curve, mean_curve(refs), budget),
            "final_success": curve[-1][1], "wall_time_s": stage.wall_time_s}


def _mean_std(values: list[float]) -> str:
    if not values:
        return "n/a"
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{statistics.mean(values):.2f} ± {statistics.stdev(values):.2f}"


def _steps(values: list[int | None]) -> str:
    return ", ".join("never" if v is None else f"{v / 1000:g}k" for v in values)


def table(rows: list[dict], tasks: list[str], recipes: list[str]) -> str:
    """Recipe × task: steps to first ≥ 0.8 per seed (scratch in the header) and FT mean ± std."""
    head = "| recipe | " + " | ".join(tasks) + " |"
    lines = [head, "|" + "---|" * (len(tasks) + 1)]
    scratch = {r["task"]: [None if v == "None" else int(v) for v in r["scratch_steps_to_0.8"].split()]
               for r in rows}
    lines.append("| from scratch (steps to 0.8, per reference seed) | "
                 + " | ".join(_steps(scratch[t]) if t in scratch else "" for t in tasks) + " |")
    for recipe in recipes:
        cells = []
        for t in tasks:
            mine = [r for r in rows if r["task"] == t and r["recipe"] == recipe]
            fts = [r["forward_transfer"] for r in mine if r["forward_transfer"] is not None]
            cells.append(f"{_steps([r['steps_to_0.8'] for r in mine])}; FT {_mean_std(fts)} "
                         f"(n={len(mine)})" if mine else "")
        lines.append(f"| {recipe} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", required=True, help="comma-separated new tasks")
    p.add_argument("--recipes", default="fresh,best", help=f"of {', '.join(RECIPES)}")
    p.add_argument("--seeds", default="0,1", help="extension seeds")
    p.add_argument("--reference-seeds", default="0",
                   help="seeds of the from-scratch references; FT is against their mean")
    p.add_argument("--base", default="quick", help="checkpoint or shipped base to extend")
    p.add_argument("--preset", default="quick", help="the base's preset, for the references")
    p.add_argument("--steps", type=int, default=60_000, help="budget per task (env steps)")
    p.add_argument("--search-steps", type=int, default=20_000)
    p.add_argument("--eval-every", type=int, default=5_000)
    p.add_argument("--runs", type=Path, default=Path("checkpoints/growth"))
    p.add_argument("--out", type=Path, default=Path("results/growth"))
    p.add_argument("--dry-run", action="store_true")
    p.add_argument("--report-only", action="store_true")
    a = p.parse_args()
    tasks, recipes = a.tasks.split(","), a.recipes.split(",")
    seeds = [int(s) for s in a.seeds.split(",")]
    ref_seeds = [int(s) for s in a.reference_seeds.split(",")]
    if unknown := set(recipes) - set(RECIPES):
        sys.exit(f"unknown recipe(s): {', '.join(sorted(unknown))}")
    a.runs.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in seeds:  # every task and recipe at the first seed before any at the next
        for task in tasks:
            ref_dirs = []
            for ref_seed in ref_seeds:  # --report-only uses the references that have finished
                with contextlib.suppress(NotRun):
                    ref_dirs.append(reference(task, ref_seed, a))
            if not ref_dirs:
                continue
            for recipe in recipes:
                try:
                    folder = extension(task, recipe, seed, ref_dirs[0], a)
                except NotRun:
                    continue
                if a.dry_run:
                    continue
                if a.report_only:
                    keep_records(folder, a)
                refs = [reference_curve(d)[1] for d in ref_dirs]
                rows.append(row(task, recipe, seed, folder, refs, a.steps))
                publish(rows, tasks, recipes, a.out)  # after each run: a long study shows as it goes


def publish(rows: list[dict], tasks: list[str], recipes: list[str], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "study.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    (out / "study.md").write_text(table(rows, tasks, recipes) + "\n")
    print(table(rows, tasks, recipes), flush=True)


if __name__ == "__main__":
    main()
