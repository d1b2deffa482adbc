"""Meta-World 3 environments: vector envs with one env per task. The task names, their ``-v2``
aliases and the benchmarks' task lists live in `paco.task_names` and are re-exported here.

Every vector env here has one sub-environment per task, in task order, so that a step yields
one transition per task and tensors stay batched by task. Each sub-environment is the env
that ``gym.make("Meta-World/MT1", env_name=..., seed=...)`` makes, with the task's 50 goals
from the run's seed; paco builds it the way that entry point does, but makes each task's goals
once per process (`task_goals`), because making them resets a fresh env about 50 times.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from functools import lru_cache, partial

import gymnasium as gym
import metaworld
import numpy as np
from gymnasium.wrappers import OrderEnforcing, TimeLimit

from paco.config import EnvConfig
from paco.env_worker import WorkerVectorEnv
from paco.task_names import (  # noqa: F401 (re-exported for the modules that make envs)
    ALL_TASKS,
    BENCHMARKS,
    resolve_task,
    resolve_tasks,
    short_name,
    task_list,
)

OBS_DIM = 39
ACTION_DIM = 4


@lru_cache(maxsize=256)
def task_goals(task: str, seed: int) -> metaworld.MT1:
    """Meta-World's MT1 benchmark of ``task``: its env class and its 50 goals drawn from
    ``seed``. Drawing them resets a fresh env once per goal (2-4 s per task on a 2-core CPU),
    so each (task, seed) is drawn once per process; the goals are immutable."""
    return metaworld.MT1(task, seed=seed)


def make_task_env(task: str, env: EnvConfig, seed: int, render: bool = False,
                  planned: bool = False) -> gym.Env:
    """One task's env as paco trains on it: Meta-World's MT1 env with ``env``'s reward,
    episode length and goal setting (``planned``: its episodes can be planned for evaluation)."""
    kwargs = {}
    if render:
        kwargs = {"render_mode": "rgb_array", "camera_name": "corner"}
    benchmark = task_goals(task, seed)
    # what gym.make("Meta-World/MT1", env_name=task, seed=seed, max_episode_steps=...,
    # disable_env_checker=True) returns, step for step (tests/test_envs.py compares them)
    inner = metaworld._init_each_env(
        env_cls=benchmark.train_classes[task],
        tasks=list(benchmark.train_tasks),
        seed=seed,
        num_tasks=1,
        reward_function_version=env.reward_version,
        terminate_on_success=False,
        **kwargs,
    )
    e = TimeLimit(OrderEnforcing(inner), max_episode_steps=env.episode_length)
    if task == "drawer-open-v3" and tuple(env.drawer_open_weights) != (1.0, 1.0):
        e = DrawerOpenReweighted(e, *env.drawer_open_weights)
    if env.goals == "fixed":
        # MT10-fixed: the first of the task's 50 seeded goals, for the whole run.
        e.get_wrapper_attr("toggle_sample_tasks_on_reset")(False)
        e.unwrapped.set_task(e.get_wrapper_attr("tasks")[0])
    return PlannedEpisodes(e) if planned else e


class DrawerOpenReweighted(gym.Wrapper):
    """drawer-open with its v2 reward's caging and opening terms weighted apart:
    5 (caging · a + opening · b), from the terms Meta-World reports in ``info``."""

    def __init__(self, env: gym.Env, caging: float, opening: float) -> None:
        super().__init__(env)
        self.caging, self.opening = caging, opening

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        reward = 5.0 * (self.caging * info["grasp_reward"] + self.opening * info["in_place_reward"])
        return obs, reward, terminated, truncated, info


class PlannedEpisodes(gym.Wrapper):
    """An evaluation env whose episodes are chosen, not drawn: each reset takes the next goal
    of a plan (indices into the task's 50 goals) and, if the plan has them, the next offset
    of the hand's starting position. An evaluation is then the same episodes whatever the
    env's random state (Meta-World ignores ``reset(seed=...)``), and distinct ones up to 50.
    Without a plan it resets as the task's own env does."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._goals: list[int] = []
        self._offsets: np.ndarray | None = None
        self._episode = 0
        self._hand_home = np.array(env.unwrapped.hand_init_pos, dtype=np.float64, copy=True)

    def plan_episodes(self, goals: Sequence[int], offsets: np.ndarray | None) -> None:
        """The goals (empty: keep the env's goal, as with fixed goals) and hand offsets (m)
        of the episodes from the next reset on, cycled if more episodes are run."""
        self._goals, self._offsets, self._episode = list(goals), offsets, 0
        if self._goals:
            self.env.get_wrapper_attr("toggle_sample_tasks_on_reset")(False)

    def reset(self, **kwargs: object):
        e = self._episode
        self._episode += 1
        if self._goals:
            tasks = self.env.get_wrapper_attr("tasks")
            self.env.unwrapped.set_task(tasks[self._goals[e % len(self._goals)]])
        hand = self._hand_home
        if self._offsets is not None and len(self._offsets):
            hand = hand + self._offsets[e % len(self._offsets)]
        self.env.unwrapped.hand_init_pos = hand
        return self.env.reset(**kwargs)


def make_vector_env(tasks: Sequence[str], env: EnvConfig, seed: int,
                    planned: bool = False) -> gym.vector.VectorEnv:
    """One sub-env per task; ``seed`` fixes the goal sets, so train and eval share goals.
    ``planned`` makes evaluation envs (`PlannedEpisodes`); with the ``worker`` strategy they
    stay in this process (an evaluation acts and steps in turn, so a child would not help)."""
    fns = [partial(make_task_env, t, env, seed, planned=planned) for t in tasks]
    if env.vector_strategy == "worker" and not planned:
        return WorkerVectorEnv(fns)
    cls = gym.vector.AsyncVectorEnv if env.vector_strategy == "async" else gym.vector.SyncVectorEnv
    return cls(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


def make_render_env(task: str, env: EnvConfig, seed: int) -> gym.Env:
    """A single task env that renders RGB frames offscreen (for videos)."""
    return make_task_env(task, env, seed, render=True)


def metaworld_settings(env: EnvConfig) -> dict[str, object]:
    """The Meta-World settings recorded with every run."""
    return {
        "reward_function_version": env.reward_version,
        "drawer_open_weights": list(env.drawer_open_weights),
        "max_episode_steps": env.episode_length,
        "goals": env.goals,
        "goal_observable": True,
        "num_goals_per_task": 50,
        "terminate_on_success": False,
        "vector_strategy": env.vector_strategy,
    }


def env_rng_state(envs: gym.vector.VectorEnv) -> str:
    """The random state of every sub-env (goal sampler and env RNGs) as JSON.

    Only RNG states are kept, never Meta-World's pickled task data, so restoring one
    from a checkpoint cannot run code.
    """
    states = []
    for env_id, ckpt in envs.call("get_checkpoint"):
        keep = {k: ckpt[k] for k in ("rng_state", "env_rng_state", "sample_tasks_on_reset")}
        states.append([env_id, keep])
    return json.dumps(states)


def restore_env_rng_state(envs: gym.vector.VectorEnv, saved: str) -> None:
    """Put back the RNG states from `env_rng_state` into freshly made envs of the same tasks."""
    wanted = dict((env_id, state) for env_id, state in json.loads(saved))
    merged = []
    for env_id, ckpt in envs.call("get_checkpoint"):
        merged.append((env_id, ckpt | wanted[env_id]))
    envs.call("load_checkpoint", merged)


def step_success(info: dict, num_envs: int) -> np.ndarray:
    """Which sub-envs reported ``success`` 1 on this step, including those that just ended.

    In gymnasium's same-step autoreset, an env that ended returns its reset info, and the
    info of its last step moves to ``info["final_info"]``.
    """
    out = np.zeros(num_envs, dtype=bool)
    for source in (info, info.get("final_info") or {}):
        if "success" in source:
            out |= (np.asarray(source["success"], dtype=float) >= 1.0) & source["_success"]
    return out


def true_next_obs(obs: np.ndarray, info: dict) -> np.ndarray:
    """The observation each transition really led to (the final one where an episode ended)."""
    if "_final_obs" not in info or not info["_final_obs"].any():
        return obs
    mask = info["_final_obs"]
    out = obs.copy()
    out[mask] = np.stack(info["final_obs"][mask])
    return out
