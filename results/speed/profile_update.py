"""Where a quick-preset training step's time goes, measured side by side in one process.

1. ``profile``: torch.profiler over quick-size updates on one thread: wall time per update
   against the CPU time of the ops that do arithmetic (matrix products, Adam, elementwise
   kernels), the rest being Python and dispatch.
2. ``threads``: one update on 1 and on 2 intra-op threads (``torch.set_num_threads``, with
   `paco.fastpath.SMALL_WORK` lifted so that `threads_for` lets the second thread work), at
   quick and at paper size, interleaved; ratio = 2 threads / 1 thread (below 1: 2 pay).
3. ``overlap``: one vector step of the quick tasks' envs and one update, run one after the
   other, against the env step in a worker thread while the update runs (what overlapping
   collection with the update could save; MuJoCo releases the GIL in its step).
4. ``short_runs``: `paco bench`'s short quick run in child processes, pinned to one CPU and
   free on all: as shipped, with ``overlap_collection``, with the update on 2 threads
   (`SMALL_WORK` lifted in the child), and with both; env steps/s, cores busy, and each
   side's speed over the pinned shipped run's, paired by round.

Only ratios between sides of one run mean anything on a loaded machine. Usage::

    python results/speed/profile_update.py [profile|threads|overlap|short_runs ...] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

import paco.fastpath
from paco.bench.common import (
    cycling,
    interleaved,
    make_agent,
    paired_ratio,
    random_batch,
    size_config,
    task_count,
)
from paco.bench.train import CHILD, child_run_on, short_run_config
from paco.envs import make_vector_env, task_list

ARITHMETIC = ("mm", "bmm", "baddbmm", "addmm", "_fused_adam", "mul", "add", "sub", "addcmul",
              "relu", "threshold_backward", "tanh", "tanh_backward", "exp", "log", "pow",
              "sum", "mean", "min", "minimum", "clamp", "lerp", "_foreach_lerp_", "where",
              "softplus", "sigmoid", "neg", "div", "copy_", "index", "cat", "stack")
"""aten ops (``aten::NAME``, in place or not) counted as arithmetic; their self CPU time is
work a faster library or a second core could shrink, the rest is overhead around it."""


def _updates(size: str, per_task_scale: int = 1) -> Callable[[], object]:
    cfg = size_config(size)
    tasks = task_count(cfg)
    torch.manual_seed(0)
    agent = make_agent(cfg, "paco", torch.device("cpu"))
    batches = [random_batch(tasks, max(1, cfg.agent.batch_size // tasks) * per_task_scale,
                            "cpu", seed) for seed in range(4)]
    return cycling(agent.update, batches)


def profile_update(n: int = 200) -> dict[str, Any]:
    """Wall ms per quick update and the share of it in arithmetic ops (one thread)."""
    torch.set_num_threads(1)
    update = _updates("quick")
    for _ in range(20):
        update()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        for _ in range(n):
            update()
        wall = (time.perf_counter() - start) / n
    averages = prof.key_averages()
    ops = {e.key: e.self_cpu_time_total / n / 1e3 for e in averages if e.key.startswith("aten::")}
    arithmetic = sum(ms for k, ms in ops.items()
                     if k.removeprefix("aten::").rstrip("_") in ARITHMETIC
                     or k.removeprefix("aten::") in ARITHMETIC)
    calls = sum(e.count for e in averages if e.key.startswith("aten::")) / n
    top = sorted(ops.items(), key=lambda kv: -kv[1])[:12]
    # the profiler's own cost per op inflates wall; time the same updates unprofiled too
    start = time.perf_counter()
    for _ in range(n):
        update()
    plain = (time.perf_counter() - start) / n
    return {"wall_ms_profiled": wall * 1e3, "wall_ms_plain": plain * 1e3,
            "aten_ops_per_update": calls, "arithmetic_self_ms": arithmetic,
            "arithmetic_share_of_plain_wall": arithmetic / (plain * 1e3),
            "top_self_ms": dict(top)}


def thread_ratio(size: str, repeats: int) -> dict[str, Any]:
    """Update wall time on 2 threads / on 1, interleaved blocks."""
    paco.fastpath.SMALL_WORK = 0  # let threads_for leave torch's thread count alone
    update = _updates(size)

    def on(threads: int) -> Callable[[], object]:
        def call() -> object:
            torch.set_num_threads(threads)
            return update()
        return call

    wall, cpu, _ = interleaved({"1": on(1), "2": on(2)}, repeats, 3, 0.3, lambda: None)
    ratios = [b / a for a, b in zip(wall["1"], wall["2"], strict=True)]
    return {"size": size, "ms_1_thread": statistics.median(wall["1"]) * 1e3,
            "ms_2_threads": statistics.median(wall["2"]) * 1e3,
            "cpu_ms_2_threads": statistics.median(cpu["2"]) * 1e3,
            "ratio_2_over_1": statistics.median(ratios)}


def overlap_ratio(repeats: int, steps: int = 150) -> dict[str, Any]:
    """Env step + update in turn, against the env step in a thread beside the update."""
    torch.set_num_threads(1)
    cfg = size_config("quick")
    envs = make_vector_env(task_list(cfg.env), cfg.env, cfg.seed)
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    update = _updates("quick")

    def env_step() -> None:
        envs.step(rng.uniform(-1, 1, (envs.num_envs, 4)).astype(np.float32))

    def in_turn() -> None:
        env_step()
        update()

    def overlapped() -> None:
        worker = threading.Thread(target=env_step)
        worker.start()
        update()
        worker.join()

    sides = {"env": env_step, "update": update, "in_turn": in_turn, "overlapped": overlapped}
    wall, _, _ = interleaved(sides, repeats, 3, 0.3, lambda: None, block=steps)
    envs.close()
    med = {k: statistics.median(v) * 1e3 for k, v in wall.items()}
    ratios = [o / t for o, t in zip(wall["overlapped"], wall["in_turn"], strict=True)]
    return {"ms": med, "env_share_in_turn": med["env"] / med["in_turn"],
            "ratio_overlapped_over_in_turn": statistics.median(ratios)}


TWO_THREADS = CHILD.replace("from paco.bench.train", "import paco.fastpath; "
                            "paco.fastpath.SMALL_WORK = 0; from paco.bench.train")
"""The bench's child run with `threads_for` leaving torch's thread count (the CPUs) alone."""


def short_runs(rounds: int) -> dict[str, Any]:
    """The short quick run per side and round (order reversed every other round)."""
    cfg = short_run_config(size_config("quick"), "quick", "cpu", tensorboard=False)
    allowed = sorted(os.sched_getaffinity(0))
    sides = {f"{cpus}_{name}": (overlap, child, allowed if cpus == "all" else allowed[:1])
             for cpus in ("one", "all")
             for name, overlap, child in [("shipped", False, CHILD), ("overlap", True, CHILD),
                                          ("2threads", False, TWO_THREADS),
                                          ("overlap_2threads", True, TWO_THREADS)]}
    runs: dict[str, list[dict[str, float]]] = {side: [] for side in sides}
    with tempfile.TemporaryDirectory(prefix="paco-short-") as tmp:
        for r in range(rounds):
            for side in list(sides)[:: 1 if r % 2 == 0 else -1]:
                overlap, child, cpus = sides[side]
                runs[side].append(child_run_on(replace(cfg, overlap_collection=overlap),
                                               Path(tmp) / f"{side}{r}", cpus, child))
    base = [x["env_steps_per_s"] for x in runs["one_shipped"]]
    return {side: {"env_steps_per_s": statistics.median(x["env_steps_per_s"] for x in v),
                   "cores_busy": statistics.median(x["cores_used"] for x in v),
                   "speedup_over_one_shipped": paired_ratio([x["env_steps_per_s"] for x in v], base)}
            for side, v in runs.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("parts", nargs="*", default=["profile", "threads", "overlap", "short_runs"])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=3, help="short_runs: rounds of all sides")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    out: dict[str, Any] = {"load_avg_1min_at_start": os.getloadavg()[0],
                           "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY")}
    if "profile" in args.parts:
        out["profile"] = profile_update()
    if "overlap" in args.parts:
        out["overlap"] = overlap_ratio(args.repeats)
    if "threads" in args.parts:
        out["threads"] = [thread_ratio(size, args.repeats) for size in ("quick", "paper")]
    if "short_runs" in args.parts:
        out["short_runs"] = short_runs(args.rounds)
    out["load_avg_1min_at_end"] = os.getloadavg()[0]
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
