"""The extension benchmark: ten new tasks for the shipped ``quick`` base, drawn before any run.

``draw`` fixes the benchmark (``tasks.json``: the tasks, the rule and seed they were drawn
with, the base, the budget and the exact commands); it refuses to replace a drawn set.
``run`` trains what has no record yet, ``--jobs`` processes at a time: per task and seed, the
default ``paco extend`` (``ext``), the same budget fine-tuning all of Φ (``ft``), and a
from-scratch one-task SAC reference (``ref``) with the extension's SAC settings. A finished
run's records (no checkpoint) are copied to ``runs/TASK/SIDE-sSEED/``; a run with records is
skipped, so the benchmark continues across sessions and machines. Run from the repository
root::

    python results/benchmark/benchmark.py draw --seed 0
    nohup python results/benchmark/benchmark.py run --jobs 2 > checkpoints/benchmark.log &

Each run is a normal run folder under ``checkpoints/benchmark/``; an interrupted reference is
resumed (``paco train --resume``), an interrupted extension (one stage, saved only at its end)
starts again. Runs call ``python -m paco.cli`` from the repository this script lies in, so a
benchmark run from a clean worktree records that worktree's commit.
"""

from __future__ import annotations

import argparse
import csv
import json
import random
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
TASKS_FILE = HERE / "tasks.json"
BASE = "quick"
BASE_TASKS = ("reach-v3", "handle-press-v3", "window-close-v3")
TUNING_TASKS = ("door-close-v3", "drawer-close-v3", "coffee-button-v3", "reach-wall-v3")
"""The four tasks `paco extend`'s default recipe was chosen on (results/growth)."""
RECORDS = {"ext": ("config.json", "extension.json"), "ft": ("config.json", "extension.json"),
           "ref": ("config.json", "metrics.csv")}


def draw(seed: int, count: int) -> dict:
    """The benchmark drawn with ``seed``: ``count`` of MT50's tasks, none of the base's or the
    tuning tasks, and the budget and commands every run uses."""
    from paco.envs import BENCHMARKS

    candidates = sorted(set(BENCHMARKS["mt50"]) - set(BASE_TASKS) - set(TUNING_TASKS))
    tasks = random.Random(seed).sample(candidates, count)
    budget = {"steps": 60_000, "search_steps": 20_000, "grow_steps": 40_000,
              "eval_every": 5_000, "eval_episodes": 10}
    common = ["--seed", "{seed}", "--no-progress", "--no-tensorboard"]
    extend = ["extend", "--checkpoint", BASE, "--new-task", "{task}",
              "--search-steps", str(budget["search_steps"]),
              "--grow-steps", str(budget["grow_steps"]), "--eval-every", str(budget["eval_every"]),
              "--eval-episodes", str(budget["eval_episodes"]), "--out", "{run}", *common]
    return {
        "rule": "random.Random(seed).sample(sorted(MT50_V3 - base tasks - tuning tasks), count)",
        "seed": seed, "count": count, "tasks": tasks,
        "base": BASE, "base_tasks": list(BASE_TASKS), "tuning_tasks": list(TUNING_TASKS),
        "seeds": [0, 1, 2], "budget": budget,
        "commands": {
            "ext": ["paco", *extend],
            "ft": ["paco", *extend[:1], "--method", "finetune", *extend[1:]],
            # the extension's SAC on the new task alone: the quick base's goals, episode
            # length and target entropy, and its batch per task (384 / 3 tasks)
            "ref": ["paco", "train", "--preset", "quick", "--tasks", "{task}", "--variant", "mtsac",
                    "--set", "agent.batch_size=128", "--goals", "random", "--episode-length", "150",
                    "--set", "agent.target_entropy=-4.0", "--steps", str(budget["steps"]),
                    "--eval-every", str(budget["eval_every"]),
                    "--eval-episodes", str(budget["eval_episodes"]), "--run-dir", "{run}", *common],
        },
        "drawn": time.strftime("%Y-%m-%d"),
    }


def command(bench: dict, side: str, task: str, seed: int, run: Path) -> list[str]:
    fill = {"{task}": task, "{seed}": str(seed), "{run}": str(run)}
    return [sys.executable, "-m", "paco.cli",
            *(fill.get(a, a) for a in bench["commands"][side][1:])]


def finished(side: str, run: Path, steps: int) -> bool:
    if side != "ref":
        return (run / "extension.json").exists()
    metrics = run / "metrics.csv"
    if not metrics.exists():
        return False
    with open(metrics, newline="") as f:
        return any(int(float(r["env_steps"])) >= steps for r in csv.DictReader(f))


def one_run(bench: dict, side: str, task: str, seed: int, a: argparse.Namespace) -> str:
    """Train one run unless its records exist; keep its records. Returns a status line."""
    name = f"{side}-s{seed}"
    kept = a.records / task / name
    if all((kept / f).exists() for f in RECORDS[side]):
        return f"{task} {name}: recorded"
    run = Path("checkpoints") / "benchmark" / task / name
    if not finished(side, ROOT / run, bench["budget"]["steps"]):
        if side == "ref" and (ROOT / run / "config.json").exists():
            cmd = [sys.executable, "-m", "paco.cli", "train", "--resume", str(run),
                   "--steps", str(bench["budget"]["steps"]), "--no-progress"]
        else:
            shutil.rmtree(ROOT / run, ignore_errors=True)  # an extension saves only at its end
            cmd = command(bench, side, task, seed, run)
        log = ROOT / "checkpoints" / "benchmark" / "logs" / f"{task}-{name}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        start = time.time()
        print(f"start {task} {name}: {' '.join(cmd[2:])}", flush=True)
        with open(log, "w") as f:
            done = subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
        if done.returncode != 0:
            return f"{task} {name}: FAILED ({done.returncode}, see {log.relative_to(ROOT)})"
        print(f"done {task} {name} in {time.time() - start:.0f} s", flush=True)
    kept.mkdir(parents=True, exist_ok=True)
    for f in RECORDS[side]:
        shutil.copy2(ROOT / run / f, kept / f)
    return f"{task} {name}: recorded now"


def plan(bench: dict, sides: list[str]) -> list[tuple[str, str, int]]:
    """Every run, each seed's extension and reference runs before the next seed's, so that a
    partial benchmark is balanced over tasks; fine-tuning last."""
    order = [(s, t, seed) for seed in bench["seeds"] for t in bench["tasks"]
             for s in ("ext", "ref") if s in sides]
    return order + [("ft", t, seed) for seed in bench["seeds"] for t in bench["tasks"]
                    if "ft" in sides]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    d = sub.add_parser("draw", help="fix the benchmark's tasks (tasks.json)")
    d.add_argument("--seed", type=int, required=True)
    d.add_argument("--count", type=int, default=10)
    r = sub.add_parser("run", help="train the runs that have no record yet")
    r.add_argument("--jobs", type=int, default=2)
    r.add_argument("--sides", default="ext,ref,ft")
    r.add_argument("--records", type=Path, default=HERE / "runs",
                   help="where finished runs' records go (default: runs/ beside this script)")
    a = p.parse_args()
    if a.what == "draw":
        if TASKS_FILE.exists():
            sys.exit(f"{TASKS_FILE.relative_to(ROOT)} exists: a drawn benchmark is not redrawn; "
                     "measure a new default on the next seed's draw in a new folder")
        TASKS_FILE.write_text(json.dumps(draw(a.seed, a.count), indent=2) + "\n")
        print(json.dumps(json.loads(TASKS_FILE.read_text())["tasks"]))
        return
    bench = json.loads(TASKS_FILE.read_text())
    runs = plan(bench, a.sides.split(","))
    with ThreadPoolExecutor(a.jobs) as pool:
        for line in pool.map(lambda job: one_run(bench, *job, a), runs):
            print(line, flush=True)


if __name__ == "__main__":
    main()
