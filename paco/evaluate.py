"""Deterministic evaluation: E episodes per task, all tasks stepped side by side.

An episode counts as a success if ``info["success"]`` is 1 at any of its steps.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np

from paco.envs import step_success

PolicyFn = Callable[[np.ndarray], np.ndarray]
"""Maps observations ``(T, obs_dim)``, one row per task, to actions ``(T, action_dim)``."""


def evaluate(
    policy: PolicyFn, envs: gym.vector.VectorEnv, episodes: int, seed: int
) -> np.ndarray:
    """Success fraction per task, in [0, 1], over ``episodes`` episodes each."""
    num_tasks = envs.num_envs
    successes = np.zeros(num_tasks)
    obs, _ = envs.reset(seed=[seed + i for i in range(num_tasks)])
    for _ in range(episodes):
        solved = np.zeros(num_tasks, dtype=bool)
        finished = np.zeros(num_tasks, dtype=bool)
        while not finished.all():
            obs, _, terminated, truncated, info = envs.step(policy(obs))
            solved |= step_success(info, num_tasks) & ~finished
            finished |= terminated | truncated
        successes += solved
    return successes / episodes


def format_table(tasks: list[str], success: np.ndarray) -> str:
    """A plain-text per-task success table with the mean on the last line."""
    width = max(len("mean"), *(len(t) for t in tasks))
    lines = [f"{'task':<{width}}  success", f"{'-' * width}  -------"]
    lines += [f"{t:<{width}}  {s:7.2f}" for t, s in zip(tasks, success, strict=True)]
    lines.append(f"{'mean':<{width}}  {float(np.mean(success)):7.2f}")
    return "\n".join(lines)
