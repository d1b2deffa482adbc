"""The ``train`` case: short real runs of the size's preset; env steps/s and the share of wall
time in each phase of the loop (``log``: the training curves), and the preset's full run
projected from them. ``ratio`` = trainer env steps/s / raw env steps/s. ``--no-tensorboard``
runs them without TensorBoard logging.
"""

from __future__ import annotations

import argparse
import statistics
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

TRAIN_STEPS = {"paper": (50, 100), "quick": (200, 300), "tiny": (10, 20)}
"""Per size: (exploration, learning) vector steps of each short ``train`` run."""
TRAIN_RUNS = {"paper": 3, "quick": 3, "tiny": 1}
"""Per size: at most this many short runs in the train case (each builds its envs afresh)."""


def bench_train(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    from paco.train import PHASES, train

    base = size_config(args.size, args.vector_strategy)
    tasks = task_count(base)
    explore, learn = TRAIN_STEPS[args.size]
    cfg = replace(
        base,
        total_steps=(explore + learn) * tasks,
        exploration_steps=explore,
        eval_every=(explore + learn) * tasks,
        eval_episodes=1,
        device=str(device),
        log=replace(base.log, tensorboard=not args.no_tensorboard),
    )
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
    return {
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
