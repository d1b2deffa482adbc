"""The ``train`` case: short real runs of the size's preset; env steps/s and the share of wall
time in each phase of the loop (``log``: the training curves), and the preset's full run
projected from them. ``ratio`` = trainer env steps/s / raw env steps/s. ``--no-tensorboard``
runs them without TensorBoard logging.

Then the same short run in child processes, pinned to one core and free on every core this
process may use, without and with ``overlap_collection``, alternating: env steps/s and the
cores each used (CPU seconds per wall second), and ``speedup_on_all_cores``: free without
overlap, and free with it, each over pinned without overlap (the paper's order on one core).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from paco.bench.collect import raw_vector_env
from paco.bench.common import SIZES, paired_ratio, size_config, task_count

if TYPE_CHECKING:
    import torch

    from paco.config import TrainConfig

TRAIN_STEPS = {"paper": (50, 100), "quick": (100, 1400), "tiny": (10, 20)}
"""Per size: (exploration, learning) vector steps of each short ``train`` run. At the quick
size the learning steps dominate, as they do in the full run (1.5 % of it explores), so the
run's speed on one core and on two is the full run's."""
TRAIN_RUNS = {"paper": 3, "quick": 3, "tiny": 1}
"""Per size: at most this many short runs in the train case (each builds its envs afresh)."""


def short_run_config(base: TrainConfig, size: str, device: str, tensorboard: bool) -> TrainConfig:
    """The size's preset ``base`` as one short run of the case (`TRAIN_STEPS`, one evaluation
    episode at its end)."""
    explore, learn = TRAIN_STEPS[size]
    steps = (explore + learn) * task_count(base)
    return replace(base, total_steps=steps, exploration_steps=explore, eval_every=steps,
                   eval_episodes=1, device=device, log=replace(base.log, tensorboard=tensorboard))


def bench_train(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    from paco.train import PHASES, train

    base = size_config(args.size, args.vector_strategy)
    tasks = task_count(base)
    explore, learn = TRAIN_STEPS[args.size]
    cfg = short_run_config(base, args.size, str(device), not args.no_tensorboard)
    raw_seconds: list[float] = []
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="paco-bench-") as tmp:
        for r in range(min(args.repeats, TRAIN_RUNS[args.size])):
            raw_seconds.append(_raw_seconds_per_step(cfg, min(explore + learn, 300)))
            timings: dict[str, float] = {}
            start = time.perf_counter()
            train(cfg, Path(tmp) / f"run{r}", progress=False, timings=timings)
            wall = time.perf_counter() - start
            runs.append({"wall": wall, "loop": sum(timings.values()), "timings": timings})
    vsteps = explore + learn
    loop_per_vstep = [run["loop"] / vsteps for run in runs]
    phase_ms = {p: statistics.median(run["timings"].get(p, 0.0) for run in runs) * 1e3
                for p in PHASES}
    share = {p: ms / sum(phase_ms.values()) for p, ms in phase_ms.items()}
    steps_per_s = statistics.median(tasks / s for s in loop_per_vstep)
    raw_per_s = statistics.median(tasks / s for s in raw_seconds)
    cores = _on_one_core_and_all(cfg, min(args.repeats, TRAIN_RUNS[args.size]))
    return cores | {
        "median_ms": {"trainer_per_vstep": statistics.median(loop_per_vstep) * 1e3,
                      "raw_per_vstep": statistics.median(raw_seconds) * 1e3},
        "ratio": paired_ratio(raw_seconds, loop_per_vstep),
        "ratio_definition": "ratio = trainer env steps/s (whole loop) / raw env steps/s",
        "shape": {"tasks": tasks, "exploration_vsteps": explore, "learning_vsteps": learn,
                  "eval_episodes": 1, "preset": SIZES[args.size],
                  "tensorboard": cfg.log.tensorboard, "log_every": cfg.log.every},
        "env_steps_per_s": steps_per_s,
        "raw_env_steps_per_s": raw_per_s,
        "share": share,
        "phase_ms_per_run": phase_ms,
        "projected_full_run_hours": _projected_hours(base, runs, explore, learn),
        "startup_s": statistics.median(run["wall"] - run["loop"] for run in runs),
    }


CORE_SIDES = {"one_core": (False, False), "all_cores": (False, True),
              "one_core_overlap": (True, False), "all_cores_overlap": (True, True)}
"""The child runs of the train case: (``overlap_collection``, free on all cores)."""


def _on_one_core_and_all(cfg: TrainConfig, rounds: int) -> dict[str, Any]:
    """The short run in child processes, each side once per round (order reversed every other
    round): median env steps/s and cores used per side, and the paired speedups."""
    allowed = sorted(os.sched_getaffinity(0))
    runs: dict[str, list[dict[str, float]]] = {side: [] for side in CORE_SIDES}
    with tempfile.TemporaryDirectory(prefix="paco-bench-cores-") as tmp:
        for r in range(rounds):
            for side in list(CORE_SIDES)[:: 1 if r % 2 == 0 else -1]:
                overlap, free = CORE_SIDES[side]
                side_cfg = replace(cfg, overlap_collection=overlap)
                cpus = allowed if free else allowed[:1]
                runs[side].append(child_run_on(side_cfg, Path(tmp) / f"{side}{r}", cpus))

    def speedup(num: str, den: str) -> float:
        return paired_ratio([x["env_steps_per_s"] for x in runs[num]],
                            [x["env_steps_per_s"] for x in runs[den]])

    return {
        "cores": {side: {"cpus": len(allowed) if CORE_SIDES[side][1] else 1,
                         "env_steps_per_s": statistics.median(x["env_steps_per_s"] for x in v),
                         "cores_used": statistics.median(x["cores_used"] for x in v)}
                  for side, v in runs.items()},
        "speedup_on_all_cores": {"in_turn": speedup("all_cores", "one_core"),
                                 "overlap": speedup("all_cores_overlap", "one_core_overlap"),
                                 "overlap_over_in_turn_on_one": speedup("all_cores_overlap",
                                                                        "one_core")},
    }


def core_lines(result: dict[str, Any]) -> list[str]:
    """The table's lines for the child runs: env steps/s and cores used per side, speedups."""
    lines = [f"{'':15} {side:<18} {v['env_steps_per_s']:7.0f} env steps/s on {v['cpus']} "
             f"cpu(s), {v['cores_used']:.2f} cores busy" for side, v in result["cores"].items()]
    speedup = result["speedup_on_all_cores"]
    lines.append(f"{'':15} all cores / one core, the same run: {speedup['in_turn']:.2f}x in "
                 f"turn, {speedup['overlap']:.2f}x with overlap_collection; overlapped on all "
                 f"cores / in turn on one: {speedup['overlap_over_in_turn_on_one']:.2f}x")
    return lines


CHILD = ("import os, sys; os.sched_setaffinity(0, map(int, sys.argv[2].split(','))); "
         "from paco.bench.train import child_run; child_run()")
"""A child run: its CPUs are set before torch loads, so torch's and OpenMP's thread counts
see only them."""


def child_run_on(cfg: TrainConfig, run_dir: Path, cpus: list[int],
                 child: str = CHILD) -> dict[str, float]:
    """One short run in a child process restricted to ``cpus``; ``child``: its code (`CHILD`,
    or a variant of it that changes a speed setting first)."""
    done = subprocess.run([sys.executable, "-c", child, str(run_dir), ",".join(map(str, cpus))],
                          input=json.dumps(dataclasses.asdict(cfg)), capture_output=True,
                          text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"the train case's child run failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.splitlines()[-1])


def child_run() -> None:
    """A child run (`CHILD`): train the config read from stdin in the folder ``argv[1]``; print
    env steps per second of its training loop and the CPU seconds it and its env processes
    spent per wall second of the whole run (the cores it kept busy)."""
    from paco.config import from_dict
    from paco.train import train

    cfg = from_dict(json.loads(sys.stdin.read()))
    timings: dict[str, float] = {}
    start, cpu_start = time.perf_counter(), _cpu_seconds()
    train(cfg, Path(sys.argv[1]), progress=False, timings=timings)
    wall, cpu = time.perf_counter() - start, _cpu_seconds() - cpu_start
    print(json.dumps({"env_steps_per_s": cfg.total_steps / sum(timings.values()),
                      "cores_used": cpu / wall}))


def _cpu_seconds() -> float:
    """User and system CPU seconds of this process and its finished children."""
    return sum(u.ru_utime + u.ru_stime for u in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))


def _raw_seconds_per_step(cfg: TrainConfig, steps: int) -> float:
    """Seconds per raw vector step with random actions, after one untimed step."""
    env = raw_vector_env(cfg, cfg.seed)
    try:
        env.reset(seed=cfg.seed)
        env.step(env.action_space.sample())
        start = time.perf_counter()
        for _ in range(steps):
            env.step(env.action_space.sample())
        return (time.perf_counter() - start) / steps
    finally:
        env.close()


def _projected_hours(base: TrainConfig, runs: list[dict[str, Any]], explore: int,
                     learn: int) -> float:
    """The preset's full run, from the short runs' median cost of each phase.

    Per vector step: env, store, the training curves' points (at the short run's own rate,
    which is at least one point a run) and loop overhead in every step, sample and update in
    learning steps, act in every step where the warm-up acts with the policy and in learning
    steps where it acts uniformly; evaluation per evaluated episode step (one episode per
    short run).
    """
    tasks = task_count(base)

    def med(phase: str) -> float:
        return statistics.median(run["timings"].get(phase, 0.0) for run in runs)

    policy_warmup = base.warmup_actions == "policy"
    every = (med("env") + med("store") + med("log") + med("other")) / (explore + learn)
    act = med("act") / (explore + learn if policy_warmup else learn)
    learning = (med("sample") + med("update")) / learn
    eval_step = med("eval") / base.env.episode_length
    total = -(-base.total_steps // tasks)
    learn_total = max(0, total - base.exploration_steps)
    acting = total if policy_warmup else learn_total
    evals = base.total_steps // base.eval_every
    eval_steps = evals * base.eval_episodes * base.env.episode_length
    return (total * every + acting * act + learn_total * learning
            + eval_steps * eval_step) / 3600
