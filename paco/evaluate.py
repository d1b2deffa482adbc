"""Deterministic evaluation: E episodes per task, all tasks stepped side by side.

An episode counts as a success if ``info["success"]`` is 1 at any of its steps.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from paco.envs import step_success

PolicyFn = Callable[[np.ndarray], np.ndarray]
"""Maps observations ``(T, obs_dim)``, one row per task, to actions ``(T, action_dim)``."""


@dataclass
class Rollouts:
    """Per env: the fraction of its episodes that succeeded and their mean return."""

    success: np.ndarray
    mean_return: np.ndarray
    env_steps: int
    """Every step taken, including those of envs waiting for the others to finish."""


def rollouts(policy: PolicyFn, envs: gym.vector.VectorEnv, episodes: int,
             seeds: list[int]) -> Rollouts:
    """``episodes`` episodes in every sub-env, the first reset with ``seeds`` (one per env).

    Envs that finish an episode early keep stepping until every env has finished it, so all
    envs run the same number of episodes; the rewards and successes of those extra steps
    are not counted.
    """
    n = envs.num_envs
    successes, returns, steps = np.zeros(n), np.zeros(n), 0
    obs, _ = envs.reset(seed=seeds)
    for _ in range(episodes):
        solved = np.zeros(n, dtype=bool)
        finished = np.zeros(n, dtype=bool)
        while not finished.all():
            obs, reward, terminated, truncated, info = envs.step(policy(obs))
            returns += np.where(finished, 0.0, reward)
            solved |= step_success(info, n) & ~finished
            finished |= terminated | truncated
            steps += n
        successes += solved
    return Rollouts(successes / episodes, returns / episodes, steps)


def evaluate(
    policy: PolicyFn, envs: gym.vector.VectorEnv, episodes: int, seed: int
) -> np.ndarray:
    """Success fraction per task, in [0, 1], over ``episodes`` episodes each."""
    return evaluate_rollouts(policy, envs, episodes, seed).success


def evaluate_rollouts(
    policy: PolicyFn, envs: gym.vector.VectorEnv, episodes: int, seed: int
) -> Rollouts:
    """`evaluate`'s episodes, with their mean return per task too (the training curves log it)."""
    return rollouts(policy, envs, episodes, [seed + i for i in range(envs.num_envs)])


def format_table(tasks: list[str], success: np.ndarray) -> str:
    """A plain-text per-task success table with the mean on the last line."""
    width = max(len("mean"), *(len(t) for t in tasks))
    lines = [f"{'task':<{width}}  success", f"{'-' * width}  -------"]
    lines += [f"{t:<{width}}  {s:7.2f}" for t, s in zip(tasks, success, strict=True)]
    lines.append(f"{'mean':<{width}}  {float(np.mean(success)):7.2f}")
    return "\n".join(lines)
