"""Deterministic evaluation: E planned episodes per task, all tasks stepped side by side.

An episode counts as a success if ``info["success"]`` is 1 at any of its steps.

Meta-World ignores ``reset(seed=...)`` and draws each goal from a generator seeded when the env
is made, so the episodes an env runs depend on its history. An evaluation here therefore plans
its episodes (`EpisodePlan`): which of the task's 50 goals each one has, chosen from a seed
without replacement, and optionally a small offset of the hand's start. The same seed gives
the same episodes, other seeds other ones, and a resumed run evaluates what an uninterrupted
one does. A deterministic policy on one goal and one start runs one episode however often it
runs it, so every result says how many *distinct* episodes it stands on.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from paco.envs import step_success

PolicyFn = Callable[[np.ndarray], np.ndarray]
"""Maps observations ``(T, obs_dim)``, one row per task, to actions ``(T, action_dim)``."""

NUM_GOALS = 50
"""Goals per task in a Meta-World MT1 env."""
EVAL_PLAN_KEY = 1_000_003
"""Keeps training's evaluation plans apart from those of ``paco eval --seed``."""


@dataclass(frozen=True)
class EpisodePlan:
    """The episodes of one evaluation, the same for every task: goal indices (none with fixed
    goals) and hand offsets in metres (none without initial-state noise)."""

    episodes: int
    goals: tuple[int, ...] = ()
    offsets: np.ndarray | None = None

    @property
    def distinct(self) -> int:
        """Distinct episodes a deterministic policy runs under this plan: one per goal and
        start, so 1 with a fixed goal and no noise."""
        if self.offsets is not None:
            return self.episodes
        return len(set(self.goals)) if self.goals else 1


def plan_episodes(seed: int | Sequence[int], episodes: int, goals: str, init_noise: float = 0.0,
                  avoid: Sequence[int] = ()) -> EpisodePlan:
    """``episodes`` episodes chosen by ``seed``: with random goals, the task's 50 goals in a
    seeded order without replacement (cycled past 50), the ones in ``avoid`` last; with
    ``init_noise`` > 0, each episode's hand starts offset by a uniform draw in
    [-init_noise, init_noise] metres per axis."""
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    chosen: tuple[int, ...] = ()
    if goals == "random":
        order = rng.permutation(NUM_GOALS)
        order = np.concatenate([order[~np.isin(order, avoid)], order[np.isin(order, avoid)]])
        chosen = tuple(int(order[e % NUM_GOALS]) for e in range(episodes))
    offsets = rng.uniform(-init_noise, init_noise, (episodes, 3)) if init_noise > 0 else None
    return EpisodePlan(episodes, chosen, offsets)


def distinct_episodes(episodes: int, goals: str, init_noise: float = 0.0) -> int:
    """How many distinct episodes per task an evaluation of ``episodes`` stands on."""
    return plan_episodes((0,), episodes, goals, init_noise).distinct


def training_plan(run_seed: int, env_steps: int, episodes: int, goals: str,
                  init_noise: float = 0.0) -> EpisodePlan:
    """The episodes of ``paco train``'s evaluation at ``env_steps``: fixed by the run's seed and
    the step, so a resume evaluates the same ones."""
    return plan_episodes((EVAL_PLAN_KEY, run_seed, env_steps), episodes, goals, init_noise)


@dataclass
class Rollouts:
    """Per env: the fraction of its episodes that succeeded and their mean return."""

    success: np.ndarray
    mean_return: np.ndarray
    env_steps: int
    """Every step taken, including those of envs waiting for the others to finish."""
    distinct: int | None = None
    """Distinct episodes behind each success (see `EpisodePlan.distinct`); None if unknown."""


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


def evaluate_planned(policy: PolicyFn, envs: gym.vector.VectorEnv, plan: EpisodePlan) -> Rollouts:
    """The plan's episodes in every sub-env of evaluation envs (``make_vector_env(...,
    planned=True)``)."""
    envs.call("plan_episodes", plan.goals, plan.offsets)
    out = rollouts(policy, envs, plan.episodes, [0] * envs.num_envs)
    out.distinct = plan.distinct
    return out


def format_table(tasks: list[str], success: np.ndarray, mean_return: np.ndarray | None = None,
                 distinct: int | None = None, episodes: int | None = None) -> str:
    """A plain-text per-task success table with the mean on the last line, the mean return
    per task if given, and a last line saying how many distinct episodes are behind it."""
    width = max(len("mean"), *(len(t) for t in tasks))
    names = [*tasks, "mean"]
    success = [*success, float(np.mean(success))]
    lines = [f"{'task':<{width}}  success", f"{'-' * width}  -------"]
    if mean_return is None:
        lines += [f"{n:<{width}}  {s:7.2f}" for n, s in zip(names, success, strict=True)]
    else:
        lines = [lines[0] + "    return", lines[1] + "  --------"]
        returns = [*mean_return, float(np.mean(mean_return))]
        lines += [f"{n:<{width}}  {s:7.2f}  {r:8.1f}"
                  for n, s, r in zip(names, success, returns, strict=True)]
    if distinct is not None and episodes is not None:
        lines.append(episodes_line(episodes, distinct))
    return "\n".join(lines)


def episodes_line(episodes: int, distinct: int) -> str:
    """What stands behind a success table: episodes per task, and how many are distinct."""
    count = f"{episodes} episode{'s' * (episodes != 1)} per task"
    if distinct == 1 and episodes > 1:
        return (f"{count}, 1 distinct: a deterministic policy on the task's one fixed goal "
                "repeats one episode (--init-noise varies the start)")
    return f"{count}, {distinct} distinct"
