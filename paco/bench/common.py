"""What the cases share: the sizes and their presets, fresh agents and random batches, and the
interleaved timing every timed case reports through (`timed`).

The sides of a case run in one process, alternating (ABAB, then BABA) after a warm-up. Each
round times a block of iterations per side; a case reports per-side medians over the rounds,
and its ratios are medians of the per-round ratios, so that load which drifts between rounds
cancels out.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import torch
from torch import Tensor

from paco.agent import MultiTaskSAC
from paco.config import VARIANTS, TrainConfig, preset
from paco.envs import ACTION_DIM, OBS_DIM, task_list

SIZES = {"paper": "paper", "quick": "quick", "tiny": "smoke"}
"""Bench size -> the training preset whose tasks, widths, K and batch it uses."""
BLOCK_SECONDS = {"paper": 0.25, "quick": 0.15, "tiny": 0.01}
"""Per size: about how long one timed block of one side lasts."""


# ----------------------------------------------------------------------------- configs


def size_config(size: str, vector_strategy: str | None = None) -> TrainConfig:
    """The size's preset, with ``vector_strategy`` where one is given."""
    cfg = preset(SIZES[size])
    if vector_strategy:
        cfg = replace(cfg, env=replace(cfg.env, vector_strategy=vector_strategy))
    return cfg


def task_count(cfg: TrainConfig) -> int:
    """How many tasks the config's envs hold."""
    return len(task_list(cfg.env))


def make_agent(cfg: TrainConfig, variant: str, device: torch.device) -> MultiTaskSAC:
    """A fresh agent of the config's widths, of the given variant, on the device."""
    agent_cfg = replace(cfg.agent, **VARIANTS[variant])
    return MultiTaskSAC(agent_cfg, task_count(cfg), OBS_DIM, ACTION_DIM).to(device)


def random_batch(num_tasks: int, per_task: int, device: torch.device | str = "cpu",
                 seed: int = 0) -> dict[str, Tensor]:
    """A batch grouped by task, ``(T, B, ...)``, of plausible random transitions."""
    g = torch.Generator().manual_seed(seed)
    t, b = num_tasks, per_task
    batch = {
        "obs": torch.randn(t, b, OBS_DIM, generator=g),
        "action": torch.rand(t, b, ACTION_DIM, generator=g) * 2 - 1,
        "reward": torch.rand(t, b, generator=g),
        "next_obs": torch.randn(t, b, OBS_DIM, generator=g),
        "done": (torch.rand(t, b, generator=g) < 0.01).float(),
    }
    return {k: v.to(device) for k, v in batch.items()}


# ----------------------------------------------------------------------------- timing


def interleaved(
    sides: dict[str, Callable[[], object]],
    repeats: int,
    warmup: int,
    block_seconds: float,
    sync: Callable[[], None],
    block: int | None = None,
) -> tuple[dict[str, list[float]], dict[str, list[float]], dict[str, int]]:
    """Wall and CPU seconds per iteration of each side, one value per round; block sizes.

    After ``warmup`` untimed calls of each side, one call per side sizes its block to about
    ``block_seconds`` (or every block is ``block`` calls); then rounds alternate the order of
    the sides. CPU time is this process's (all its threads), so on a shared machine it
    leaves out time spent waiting for a core.
    """
    for fn in sides.values():
        for _ in range(warmup):
            fn()
    sync()
    blocks = dict.fromkeys(sides, block or 1)
    if block is None:
        for name, fn in sides.items():
            start = time.perf_counter()
            fn()
            sync()
            took = time.perf_counter() - start
            blocks[name] = max(1, min(10_000, round(block_seconds / max(took, 1e-9))))
    wall: dict[str, list[float]] = {name: [] for name in sides}
    cpu: dict[str, list[float]] = {name: [] for name in sides}
    names = list(sides)
    for r in range(repeats):
        for name in names if r % 2 == 0 else names[::-1]:
            fn, n = sides[name], blocks[name]
            sync()
            start, start_cpu = time.perf_counter(), time.process_time()
            for _ in range(n):
                fn()
            sync()
            wall[name].append((time.perf_counter() - start) / n)
            cpu[name].append((time.process_time() - start_cpu) / n)
    return wall, cpu, blocks


def paired_ratio(num: list[float], den: list[float]) -> float:
    """The median over rounds of num / den."""
    return statistics.median(a / b for a, b in zip(num, den, strict=True))


def timed(
    args: argparse.Namespace,
    device: torch.device,
    sides: dict[str, Callable[[], object]],
    ratios: dict[str, tuple[str, str]],
    block: int | None = None,
    **fields: Any,
) -> dict[str, Any]:
    """Time the sides interleaved; medians, and each ratio (numerator side, denominator side)."""
    wall, cpu, blocks = interleaved(sides, args.repeats, args.warmup, BLOCK_SECONDS[args.size],
                                    _sync_for(device), block)
    out: dict[str, Any] = {
        "median_ms": {k: statistics.median(v) * 1e3 for k, v in wall.items()},
        "median_cpu_ms": {k: statistics.median(v) * 1e3 for k, v in cpu.items()},
    }
    for key, (num, den) in ratios.items():
        out[key] = paired_ratio(wall[num], wall[den])
        out[f"cpu_{key}"] = paired_ratio(cpu[num], cpu[den])
    out["ratio_definition"] = "; ".join(f"{k} = {n} / {d}" for k, (n, d) in ratios.items())
    return out | {"iterations_per_round": blocks} | fields


def _sync_for(device: torch.device) -> Callable[[], None]:
    if device.type == "cuda":
        return torch.cuda.synchronize
    return lambda: None


def cycling(fn: Callable[[Any], object], items: list[Any]) -> Callable[[], object]:
    """A no-argument call of ``fn`` on the next of ``items``, round and round."""
    state = {"i": 0}

    def call() -> object:
        state["i"] = (state["i"] + 1) % len(items)
        return fn(items[state["i"]])

    return call
