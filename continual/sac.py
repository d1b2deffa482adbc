"""SAC on the new task alone, reusing `MultiTaskSAC.update` on a one-task view of the agent.

The view is a `MultiTaskSAC` with T = 1 whose actor and critic are the modules being trained
(frozen or grown ones), whose W is the single row w_new, and whose temperature is the new
task's. Its optimisers cover only the tensors that require grad.

The new task learns as a task trained from scratch would, but for its actor's start: it
gets a critic of its own (`NewTaskCritic`) and the initial temperature (``init_alpha``).

The extreme-loss rule in a stage: masking a task (A.2.4) exists to keep one task's exploding
loss out of the parameters that the other tasks share. In a stage, every tensor that learns
(w_new, the new task's critic, the new groups) belongs to the new task alone, and the old
groups are frozen, so there is nothing to protect, and no healthy task to reset w_new from.
Masking an honest large TD error would only stop the one task that learns (with the shared
critic as its start, every update of a new task on a quick base was masked: its loss was
5,800-7,700 against ε = 3,000). So a stage runs with ε = ∞: only a NaN or infinite loss is
masked, and a diverged stage is caught at its next evaluation.
"""

from __future__ import annotations

import math
import sys
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from paco.agent import MASKED_STREAK_WARNING, AgentParts, MultiTaskSAC, build_critic
from paco.buffer import TaskReplayBuffer
from paco.config import AgentConfig, EnvConfig
from paco.envs import ACTION_DIM, OBS_DIM, make_vector_env
from paco.fastpath import one_blas_thread
from paco.nn import Actor
from paco.replay_loop import ReplayLoop

STAGE_EXTREME_LOSS = math.inf
"""ε in a stage's one-task view: only non-finite losses are masked (see the module doc)."""
LOSS_WINDOW = 100
"""Updates averaged for a phase's critic loss at its start and at its end."""


class NewTaskCritic(nn.Module):
    """The new task's own critic in a stage: a twin critic of the agent's widths with a single
    parameter group, freshly initialised, used with the code [1] whatever w it is given.

    A new task starts with a critic of its own, as a task trained from scratch does, not
    with the shared critic composed at the best subspace point: that one predicts the old
    tasks' values (on a quick base its loss on a new task started near 35,000, against about
    60 for a fresh one), and the actor, which follows its gradient, is led back to the old
    skills. w_new then learns from the actor's loss alone. With ``grow_critic="search"``
    the single group becomes the new groups of the shared critic after growth (see
    `_grow_and_train`); the default growth starts them from the shared critic at the best
    point instead, since there the actor's new groups can leave the old skill (results
    section 5).
    """

    def __init__(self, cfg: AgentConfig) -> None:
        super().__init__()
        one = replace(cfg, num_groups=1)  # drawn as the agent's critics are (``cfg.init``)
        self.critic = build_critic(one, 1, OBS_DIM, ACTION_DIM)

    def forward(self, obs: Tensor, action: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        code = torch.ones(*w.shape[:-1], 1, dtype=w.dtype, device=w.device)
        return self.critic(obs, action, code)


def task_view(cfg: AgentConfig, actor: Actor, critic: nn.Module, w: Tensor,
              log_alpha: float, learns_w: bool = True) -> MultiTaskSAC:
    """A one-task agent over ``actor`` and ``critic`` (trained as they are: what is frozen
    stays frozen) that starts at w (K,); w learns only if ``learns_w``."""
    view_cfg = replace(cfg, num_groups=w.numel(), extreme_loss_threshold=STAGE_EXTREME_LOSS)
    parts = AgentParts(actor, critic, w.detach().clone()[None], torch.tensor([float(log_alpha)]),
                       learns_w=learns_w)
    return MultiTaskSAC(view_cfg, 1, OBS_DIM, ACTION_DIM, parts)


@dataclass
class UpdateLog:
    """What one phase's updates did: how many, how many were masked, the longest masked run,
    and the critic loss over its first and last `LOSS_WINDOW` updates."""

    task: str
    updates: int = 0
    masked: int = 0
    longest_masked_run: int = 0
    masked_run: int = 0
    first_losses: list[float] = field(default_factory=list)
    last_losses: deque[float] = field(default_factory=lambda: deque(maxlen=LOSS_WINDOW))

    def add(self, stats: dict[str, Tensor]) -> None:
        loss, masked = float(stats["critic_loss"][0]), bool(stats["extreme"][0])
        self.updates += 1
        self.masked += masked
        self.masked_run = self.masked_run + 1 if masked else 0
        self.longest_masked_run = max(self.longest_masked_run, self.masked_run)
        if self.masked_run == MASKED_STREAK_WARNING:
            tqdm.write(f"warning: {self.task}: {self.masked_run} consecutive updates masked as "
                       "extreme (its loss is not finite): it is not learning", file=sys.stderr)
        if len(self.first_losses) < LOSS_WINDOW:
            self.first_losses.append(loss)
        self.last_losses.append(loss)

    def summary(self) -> dict[str, Any]:
        """The counts and losses that extension.json records for the phase."""
        def mean(losses: list[float] | deque[float]) -> float | None:
            return float(np.mean(losses)) if losses else None

        return {"updates": self.updates, "masked_updates": self.masked,
                "longest_masked_run": self.longest_masked_run,
                "critic_loss_start": mean(self.first_losses),
                "critic_loss_end": mean(self.last_losses)}


class TaskLearner:
    """The new task's training env and replay buffer; each `step` acts, stores and updates.

    Actions come from the view's own stochastic policy from the first step (no random
    exploration, which would throw away the starting point); updates begin once the buffer
    holds ``warmup`` transitions. One update per env step, as in ``paco train``. Each `run`
    keeps an `UpdateLog` of its updates in ``log``.
    """

    def __init__(self, task: str, env: EnvConfig, env_seed: int, capacity: int, batch: int,
                 warmup: int, reset_seed: int) -> None:
        self.task = task
        envs = make_vector_env([task], env, env_seed)
        obs, _ = envs.reset(seed=[reset_seed])
        self.loop = ReplayLoop(envs, TaskReplayBuffer(1, capacity, OBS_DIM, ACTION_DIM), obs)
        # a child stream: the env's own reset(seed=reset_seed) draws from the parent one
        self.rng = np.random.default_rng(np.random.SeedSequence(reset_seed).spawn(1)[0])
        self.batch = batch
        self.warmup = max(1, warmup)
        self.updates = 0
        self.log = UpdateLog(task)

    def step(self, view: MultiTaskSAC) -> dict[str, Tensor] | None:
        """Act with the view's stochastic policy, store, and update once the buffer holds
        ``warmup`` transitions: `paco train`'s step (`ReplayLoop`) on one task. Returns the
        update's stats, or None before updates begin."""
        self.loop.collect(view.explore(self.loop.obs, self.rng))
        if self.loop.buffer.size < self.warmup:
            return None
        stats = self.loop.learn(view, self.batch)
        self.log.add(stats)
        self.updates += 1
        return stats

    def run(self, view: MultiTaskSAC, steps: int, eval_every: int,
            evaluate: Callable[[int], bool], bar: tqdm) -> int:
        """Up to ``steps`` env steps; ``evaluate(step)`` runs every ``eval_every`` steps and at
        the end, and stops the run by returning True. Returns the steps taken."""
        self.log = UpdateLog(self.task)
        with one_blas_thread():
            for step in range(1, steps + 1):
                self.step(view)
                bar.update(1)
                if (step % eval_every == 0 or step == steps) and evaluate(step):
                    return step
        return steps

    def close(self) -> None:
        self.loop.envs.close()


def snapshot(module: nn.Module) -> dict[str, Tensor]:
    """A detached copy of a module's state (to restore the best point later)."""
    return {k: v.detach().clone() for k, v in module.state_dict().items()}
