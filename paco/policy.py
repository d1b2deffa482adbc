"""Loading trained agents: ``paco.load(path)`` gives a `Policy` that acts per task."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from paco.agent import MultiTaskSAC
from paco.bases import load_checkpoint
from paco.checkpoint import agent_from_checkpoint, selection_of
from paco.config import EVAL_SEED, TrainConfig, from_dict
from paco.envs import OBS_DIM, make_vector_env, resolve_task
from paco.errors import PacoError
from paco.evaluate import evaluate_planned, format_table, plan_episodes, training_plan


class Policy:
    """A trained multi-task policy: ``act(obs, task)`` for any of its ``tasks``."""

    def __init__(self, agent: MultiTaskSAC, tasks: list[str], config: TrainConfig, path: Path,
                 env_steps: int | None = None, selection: dict[str, Any] | None = None):
        self.agent = agent.eval()
        self.tasks = list(tasks)
        self.config = config
        self.path = path
        self.env_steps = env_steps
        """The env steps (all tasks together) the checkpoint was trained for."""
        self.selection = selection
        """For a run's best checkpoint, the training evaluation it was chosen on:
        ``{"mean_success": ..., "env_steps": ...}``; None for any other checkpoint."""
        self._aliases_noted: set[str] = set()

    @property
    def num_groups(self) -> int:
        """K, the number of parameter groups (the one-hot width for ``mtsac``)."""
        return int(self.agent.composition.shape[1])

    @property
    def composition(self) -> torch.Tensor:
        """The T × K composition table W, one row w_τ per task."""
        return self.agent.composition.detach().clone()

    def task_index(self, task: str | int) -> int:
        if isinstance(task, int | np.integer):
            if not 0 <= task < len(self.tasks):
                raise PacoError(f"task index {task} out of range for {len(self.tasks)} tasks")
            return int(task)
        name = resolve_task(task, notify=task not in self._aliases_noted)
        self._aliases_noted.add(task)  # the -v2 notice once per name, not on every step
        if name not in self.tasks:
            raise PacoError(f"task {name} is not in this checkpoint; it has {', '.join(self.tasks)}")
        return self.tasks.index(name)

    @torch.inference_mode()
    def act(self, obs: np.ndarray, task: str | int, deterministic: bool = True) -> np.ndarray:
        """Actions ``(B, 4)`` for Meta-World observations ``(B, 39)`` of one task."""
        obs = np.asarray(obs, dtype=np.float32)
        single = obs.ndim == 1
        if single:
            obs = obs[None]
        if obs.ndim != 2 or obs.shape[1] != OBS_DIM:
            raise PacoError(f"obs must have shape (B, {OBS_DIM}), got {tuple(obs.shape)}")
        t = self.task_index(task)
        w = self.agent.composition[t]
        x = torch.from_numpy(obs)
        actor = self.agent.actor
        action = actor.deterministic(x, w) if deterministic else actor.sample(x, w)[0]
        out = action.numpy()
        return out[0] if single else out


@dataclass
class Evaluation:
    """A policy's deterministic evaluation on planned episodes (see `paco.evaluate`)."""

    tasks: list[str]
    success: np.ndarray
    mean_return: np.ndarray
    episodes: int
    distinct: int
    seed: int
    init_noise: float
    fresh: int | None = None
    """For a best checkpoint: of the episodes, how many differ from those it was chosen on."""

    def table(self) -> str:
        return format_table(self.tasks, self.success, self.mean_return, self.distinct,
                            self.episodes)

    def to_json(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "distinct_episodes": self.distinct,
            "seed": self.seed,
            "init_noise": self.init_noise,
            "success": dict(zip(self.tasks, map(float, self.success), strict=True)),
            "mean_return": dict(zip(self.tasks, map(float, self.mean_return), strict=True)),
            "mean_success": float(self.success.mean()),
        }


def evaluate_policy(policy: Policy, episodes: int, seed: int | None = None,
                    init_noise: float | None = None) -> Evaluation:
    """``policy`` on ``episodes`` planned episodes per task, chosen by ``seed`` (default
    `EVAL_SEED`; `paco.evaluate.plan_episodes`): ``paco eval`` and the end of ``paco train``
    measure here. A best checkpoint's plan puts the goals it was chosen on last, so that its
    episodes are fresh ones as far as the task's 50 goals allow."""
    seed = EVAL_SEED if seed is None else seed
    cfg = policy.config
    noise = cfg.eval_init_noise if init_noise is None else init_noise
    chosen = policy.selection
    avoid: tuple[int, ...] = ()
    if chosen:
        avoid = training_plan(cfg.seed, chosen["env_steps"], cfg.eval_episodes, cfg.env.goals,
                              cfg.eval_init_noise).goals
    plan = plan_episodes((seed,), episodes, cfg.env.goals, noise, avoid)
    envs = make_vector_env(policy.tasks, cfg.env, cfg.seed, planned=True)
    try:
        out = evaluate_planned(policy.agent.eval_actions, envs, plan)
    finally:
        envs.close()
    fresh = None
    if chosen and cfg.env.goals == "fixed":  # one goal: only a varied start makes others
        fresh = episodes if noise > 0 else 0
    elif chosen:
        fresh = sum(g not in avoid for g in plan.goals)
    return Evaluation(policy.tasks, out.success, out.mean_return, episodes, plan.distinct, seed,
                      noise, fresh)


def load(path: str | Path, best: bool = False) -> Policy:
    """Load a checkpoint file, or a run folder's newest checkpoint (with ``best``, its
    ``checkpoints/best.ckpt``), as a `Policy`."""
    ckpt, file = load_checkpoint(path, best)
    agent = agent_from_checkpoint(ckpt, file)
    return Policy(agent, ckpt["tasks"], from_dict(ckpt["config"]), file, ckpt.get("env_steps"),
                  selection_of(ckpt, file))
