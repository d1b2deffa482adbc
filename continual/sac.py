"""SAC on the new task alone, reusing `MultiTaskSAC.update` on a one-task view of the agent.

The view is a `MultiTaskSAC` with T = 1 whose actor and critic are the modules being trained
(frozen or grown ones), whose W is the single row w_new, and whose temperature is the new
task's. Its optimisers cover only the tensors that require grad.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from paco.agent import Actor, MultiTaskSAC, TwinCritic, one_blas_thread
from paco.buffer import TaskReplayBuffer
from paco.config import AgentConfig, EnvConfig
from paco.envs import ACTION_DIM, OBS_DIM, make_vector_env, true_next_obs


def task_view(cfg: AgentConfig, actor: Actor, critic: TwinCritic, w: Tensor,
              log_alpha: float) -> MultiTaskSAC:
    """A one-task agent over ``actor`` and ``critic`` that starts at w (K,)."""
    view = MultiTaskSAC(replace(cfg, num_groups=w.numel()), 1, OBS_DIM, ACTION_DIM)
    view.actor = actor
    view.critic = critic
    view.critic_target = copy.deepcopy(critic).requires_grad_(False)
    view.composition = nn.Parameter(w.detach().clone()[None])
    with torch.no_grad():
        view.log_alpha.fill_(log_alpha)
    view.make_optimizers()
    return view


class TaskLearner:
    """The new task's training env and replay buffer; each `step` acts, stores and updates.

    Actions come from the view's own stochastic policy from the first step (no random
    exploration, which would throw away the starting point); updates begin once the buffer
    holds ``warmup`` transitions. One update per env step, as in ``paco train``.
    """

    def __init__(self, task: str, env: EnvConfig, env_seed: int, capacity: int, batch: int,
                 warmup: int, reset_seed: int) -> None:
        self.envs = make_vector_env([task], env, env_seed)
        self.buffer = TaskReplayBuffer(1, capacity, OBS_DIM, ACTION_DIM)
        self.obs, _ = self.envs.reset(seed=[reset_seed])
        # a child stream: the env's own reset(seed=reset_seed) draws from the parent one
        self.rng = np.random.default_rng(np.random.SeedSequence(reset_seed).spawn(1)[0])
        self.batch = batch
        self.warmup = max(1, warmup)
        self.updates = 0

    def step(self, view: MultiTaskSAC) -> None:
        action = view.explore(self.obs, self.rng)
        next_obs, reward, terminated, _, info = self.envs.step(action)
        self.buffer.add(obs=self.obs, action=action, reward=reward,
                        next_obs=true_next_obs(next_obs, info), done=terminated)
        self.obs = next_obs
        if self.buffer.size >= self.warmup:
            view.update(self.buffer.sample(self.batch))
            self.updates += 1

    def run(self, view: MultiTaskSAC, steps: int, eval_every: int,
            evaluate: Callable[[int], bool], bar: tqdm) -> int:
        """Up to ``steps`` env steps; ``evaluate(step)`` runs every ``eval_every`` steps and at
        the end, and stops the run by returning True. Returns the steps taken."""
        with one_blas_thread():
            for step in range(1, steps + 1):
                self.step(view)
                bar.update(1)
                if (step % eval_every == 0 or step == steps) and evaluate(step):
                    return step
        return steps

    def close(self) -> None:
        self.envs.close()


def snapshot(module: nn.Module) -> dict[str, Tensor]:
    """A detached copy of a module's state (to restore the best point later)."""
    return {k: v.detach().clone() for k, v in module.state_dict().items()}

