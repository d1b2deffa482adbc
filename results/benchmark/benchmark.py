"""The extension benchmark: new tasks for the shipped ``quick`` base, drawn before any run, and
the ``cpu5`` sequence with three seeds per method.

``draw`` fixes the benchmark (``tasks.json``: the tasks, the rule and seed they were drawn
with, the base, the budget and the exact commands); it refuses to replace a drawn set.
``sequence`` writes ``cpu5.json``, the same for the cpu5 sequence. ``run --plan NAME`` trains
what has no record yet, ``--jobs`` processes at a time. For the benchmark, per task and seed:
the default ``paco extend`` (``ext``), the same budget fine-tuning all of Φ (``ft``), and a
from-scratch one-task SAC reference (``ref``) with the extension's SAC settings. For cpu5, per
seed: the whole sequence with each method, and per task and seed a reference. A finished run's
records (no checkpoint) are copied to ``runs/`` (``cpu5/`` for the sequence); a run with
records is skipped, so the study continues across sessions and machines. From the repository
root::

    python results/benchmark/benchmark.py draw --seed 0
    nohup python results/benchmark/benchmark.py run --jobs 2 > checkpoints/benchmark.log &
    python results/benchmark/benchmark.py report      # summary.json, from the records

Each run is a normal run folder under ``checkpoints/benchmark/``. An interrupted reference is
resumed (``paco train --resume``), a sequence with a finished stage too (``paco extend
--resume``); an extension with none starts again. Runs call ``python -m paco.cli`` from the
repository this script lies in, so a study run from a clean worktree records its commit.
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
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
PLANS = {"benchmark": HERE / "tasks.json", "cpu5": HERE / "cpu5.json"}
BASE = "quick"
BASE_TASKS = ("reach-v3", "handle-press-v3", "window-close-v3")
TUNING_TASKS = ("door-close-v3", "drawer-close-v3", "coffee-button-v3", "reach-wall-v3")
"""The four tasks `paco extend`'s default recipe was chosen on (results/growth)."""
CPU5 = ("drawer-close-v3", "door-close-v3", "coffee-button-v3", "reach-wall-v3", "window-open-v3")
RECORDS = {"extend": ("config.json", "extension.json"), "train": ("config.json", "metrics.csv")}


def commands(budget: dict, learn: list[str]) -> dict[str, list[str]]:
    """The commands of a study: ``learn`` (what the new tasks are) learned by the default
    ``paco extend`` and by fine-tuning, and the one-task reference, each on ``budget``."""
    common = ["--seed", "{seed}", "--no-progress", "--no-tensorboard"]
    extend = ["paco", "extend", "--checkpoint", BASE, *learn,
              "--search-steps", str(budget["search_steps"]),
              "--grow-steps", str(budget["grow_steps"]), "--eval-every", str(budget["eval_every"]),
              "--eval-episodes", str(budget["eval_episodes"]), "--out", "{run}", *common]
    return {
        "ext": extend,
        "ft": [*extend[:2], "--method", "finetune", *extend[2:]],
        # the extension's SAC on the new task alone: the quick base's goals, episode
        # length and target entropy, and its batch per task (384 / 3 tasks)
        "ref": ["paco", "train", "--preset", "quick", "--tasks", "{task}", "--variant", "mtsac",
                "--set", "agent.batch_size=128", "--goals", "random", "--episode-length", "150",
                "--set", "agent.target_entropy=-4.0", "--steps", str(budget["steps"]),
                "--eval-every", str(budget["eval_every"]),
                "--eval-episodes", str(budget["eval_episodes"]), "--run-dir", "{run}", *common],
    }


def draw(seed: int, count: int) -> dict:
    """The benchmark drawn with ``seed``: ``count`` of MT50's tasks, none of the base's or the
    tuning tasks, and the budget and commands every run uses."""
    from paco.envs import BENCHMARKS

    candidates = sorted(set(BENCHMARKS["mt50"]) - set(BASE_TASKS) - set(TUNING_TASKS))
    tasks = random.Random(seed).sample(candidates, count)
    budget = {"steps": 60_000, "search_steps": 20_000, "grow_steps": 40_000,
              "eval_every": 5_000, "eval_episodes": 10}
    return {
        "rule": "random.Random(seed).sample(sorted(MT50_V3 - base tasks - tuning tasks), count)",
        "seed": seed, "count": count, "tasks": tasks,
        "base": BASE, "base_tasks": list(BASE_TASKS), "tuning_tasks": list(TUNING_TASKS),
        "seeds": [0, 1, 2], "budget": budget,
        "commands": commands(budget, ["--new-task", "{task}"]),
        "drawn": time.strftime("%Y-%m-%d"),
    }


def sequence() -> dict:
    """The cpu5 sequence on the quick base: 100k env steps per stage, as results section 4."""
    budget = {"steps": 100_000, "search_steps": 20_000, "grow_steps": 80_000,
              "eval_every": 5_000, "eval_episodes": 10}
    return {"sequence": "cpu5", "tasks": list(CPU5), "base": BASE, "seeds": [0, 1, 2],
            "budget": budget, "commands": commands(budget, ["--sequence", "cpu5"])}


@dataclass(frozen=True)
class Job:
    """One run of a study: its command's side, task (None for a whole sequence) and seed."""

    side: str
    task: str | None
    seed: int
    name: str
    """Its folder's name, under checkpoints/benchmark/ and under the records."""

    @property
    def kind(self) -> str:
        return "train" if self.side == "ref" else "extend"


def plan(study: dict) -> list[Job]:
    """Every run of a study; each seed's before the next seed's, so that a partial study is
    balanced; the benchmark's fine-tuning runs last."""
    seeds, tasks = study["seeds"], study["tasks"]
    if "sequence" in study:
        return [Job(side, None, seed, f"{side}-s{seed}") for seed in seeds for side in ("ext", "ft")] \
            + [Job("ref", t, seed, f"ref-{t}-s{seed}") for seed in seeds for t in tasks]
    first = [Job(side, t, seed, f"{t}/{side}-s{seed}") for seed in seeds for t in tasks
             for side in ("ext", "ref")]
    return first + [Job("ft", t, seed, f"{t}/ft-s{seed}") for seed in seeds for t in tasks]


def stages_done(run: Path) -> tuple[int, int] | None:
    """(finished stages, planned stages) of an extension run folder; None without a report."""
    try:
        report = json.loads((run / "extension.json").read_text())
    except (OSError, ValueError):
        return None
    return len(report["stages"]), len(report["new_tasks"])


def finished(job: Job, run: Path, steps: int) -> bool:
    if job.kind == "extend":
        done = stages_done(run)
        return done is not None and done[0] == done[1]
    if not (run / "metrics.csv").exists():
        return False
    with open(run / "metrics.csv", newline="") as f:
        return any(int(float(r["env_steps"])) >= steps for r in csv.DictReader(f))


IN_TURN = ["--set", "overlap_collection=false", "--set", "env.vector_strategy=sync"]
"""Added to a reference's ``paco train --preset quick``: from commit 288bf12 on, ``quick``
steps its envs beside each update, which the fixed commands predate. With these two settings
the command trains what it trained when the study was fixed (its config.json records both)."""


def command(study: dict, job: Job, run: Path) -> list[str]:
    """What trains ``job`` from where its folder ``run`` stands."""
    python = [sys.executable, "-m", "paco.cli"]
    if job.kind == "train" and (ROOT / run / "config.json").exists():
        return [*python, "train", "--resume", str(run), "--steps", str(study["budget"]["steps"]),
                "--no-progress"]
    if job.kind == "extend" and stages_done(ROOT / run):
        return [*python, "extend", "--resume", str(run), "--no-progress", "--no-tensorboard"]
    shutil.rmtree(ROOT / run, ignore_errors=True)  # an extension saves only at a stage's end
    fill = {"{task}": job.task or "", "{seed}": str(job.seed), "{run}": str(run)}
    fixed = [fill.get(a, a) for a in study["commands"][job.side][1:]]
    if fixed[:3] == ["train", "--preset", "quick"]:
        fixed += IN_TURN  # the settings every reference ran with before quick overlapped
    return [*python, *fixed]


def one_run(study: dict, job: Job, records: Path, folder: Path) -> str:
    """Train one run unless its records exist; keep its records. Returns a status line."""
    kept = records / job.name
    if all((kept / f).exists() for f in RECORDS[job.kind]):
        return f"{job.name}: recorded"
    run = folder / job.name
    if not finished(job, ROOT / run, study["budget"]["steps"]):
        cmd = command(study, job, run)
        log = ROOT / folder / "logs" / f"{job.name.replace('/', '-')}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        start = time.time()
        print(f"start {job.name}: {' '.join(cmd[2:])}", flush=True)
        with open(log, "a") as f:
            done = subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
        if done.returncode != 0:
            return f"{job.name}: FAILED ({done.returncode}, see {log.relative_to(ROOT)})"
        print(f"done {job.name} in {time.time() - start:.0f} s", flush=True)
    kept.mkdir(parents=True, exist_ok=True)
    for f in RECORDS[job.kind]:
        shutil.copy2(ROOT / run / f, kept / f)
    return f"{job.name}: recorded now"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    d = sub.add_parser("draw", help="fix the benchmark's tasks (tasks.json)")
    d.add_argument("--seed", type=int, required=True)
    d.add_argument("--count", type=int, default=10)
    sub.add_parser("sequence", help="fix the cpu5 sequence study (cpu5.json)")
    sub.add_parser("report", help="write summary.json from the benchmark's records")
    r = sub.add_parser("run", help="train the runs that have no record yet")
    r.add_argument("--plan", choices=sorted(PLANS), default="benchmark")
    r.add_argument("--jobs", type=int, default=2)
    r.add_argument("--records", type=Path,
                   help="where finished runs' records go (default: runs/ or cpu5/ beside this "
                        "script)")
    a = p.parse_args()
    if a.what in ("draw", "sequence"):
        file = PLANS["benchmark" if a.what == "draw" else "cpu5"]
        if file.exists():
            sys.exit(f"{file.relative_to(ROOT)} exists: a fixed study is not redrawn; measure a "
                     "new default on the next seed's draw in a new folder")
        study = draw(a.seed, a.count) if a.what == "draw" else sequence()
        file.write_text(json.dumps(study, indent=2) + "\n")
        print(json.dumps(study["tasks"]))
        return
    if a.what == "report":
        from analysis.benchmark import summarize, summary_json

        study = json.loads(PLANS["benchmark"].read_text())
        summary = summarize(study, HERE / "runs")
        (HERE / "summary.json").write_text(summary_json(study, summary, HERE / "runs"))
        print(f"wrote {(HERE / 'summary.json').relative_to(ROOT)}")
        return
    study = json.loads(PLANS[a.plan].read_text())
    records = a.records or HERE / ("runs" if a.plan == "benchmark" else "cpu5")
    folder = Path("checkpoints") / "benchmark" / ("" if a.plan == "benchmark" else "cpu5")
    with ThreadPoolExecutor(a.jobs) as pool:
        for line in pool.map(lambda job: one_run(study, job, records, folder), plan(study)):
            print(line, flush=True)


if __name__ == "__main__":
    main()
