"""The ``collect`` case: one vector step as the trainer takes it (actor actions, then
``envs.step``) against raw ``gym.make_vec`` stepping of the same tasks with random actions.
``ratio`` = raw time / trainer time, the share of raw throughput the trainer keeps;
``ratio_mtsac`` is the same with a Multi-Task SAC actor, for comparison.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from paco.agent import MultiTaskSAC
from paco.bench.common import make_agent, size_config, task_count, timed
from paco.config import TrainConfig
from paco.envs import make_vector_env, task_list
from paco.fastpath import one_blas_thread


def raw_vector_env(cfg: TrainConfig, seed: int) -> gym.vector.VectorEnv:
    """The same tasks through ``gym.make_vec`` (Meta-World's own vector entry point; ``sync``
    for paco's own ``worker`` strategy, which Meta-World does not have)."""
    strategy = cfg.env.vector_strategy
    return gym.make_vec(
        "Meta-World/custom-mt-envs",
        vector_strategy="sync" if strategy == "worker" else strategy,
        envs_list=list(task_list(cfg.env)),
        seed=seed,
        max_episode_steps=cfg.env.episode_length,
        reward_function_version=cfg.env.reward_version,
    )


def bench_collect(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    cfg = size_config(args.size, args.vector_strategy)
    torch.manual_seed(0)
    agents = {"trainer": make_agent(cfg, "paco", device),
              "trainer_mtsac": make_agent(cfg, "mtsac", device)}
    envs = make_vector_env(task_list(cfg.env), cfg.env, cfg.seed)
    raw = raw_vector_env(cfg, cfg.seed)
    state = {"obs": envs.reset(seed=cfg.seed)[0]}
    raw.reset(seed=cfg.seed)
    raw.action_space.seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)

    def trainer_step(agent: MultiTaskSAC) -> Callable[[], None]:
        def step() -> None:
            state["obs"] = envs.step(agent.explore(state["obs"], rng))[0]
        return step

    def raw_step() -> None:
        raw.step(raw.action_space.sample())

    sides = {name: trainer_step(agent) for name, agent in agents.items()} | {"raw": raw_step}
    shape = {"tasks": task_count(cfg), "vector_strategy": cfg.env.vector_strategy}
    try:
        with one_blas_thread():
            # A block of one episode per side: a step's cost depends on where in the
            # episode it falls, and every block then covers each point once.
            out = timed(args, device, sides,
                        {"ratio": ("raw", "trainer"), "ratio_mtsac": ("raw", "trainer_mtsac")},
                        block=cfg.env.episode_length, shape=shape)
    finally:
        envs.close()
        raw.close()
    if cfg.env.vector_strategy != "sync":  # the envs' CPU time is in their subprocesses
        out["median_cpu_ms"] = out["cpu_ratio"] = out["cpu_ratio_mtsac"] = None
    return out
