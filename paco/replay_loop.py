"""One step of off-policy training, shared by ``paco train`` and ``paco extend``'s stages: act
in every task's env and store the transitions in the replay buffer (`ReplayLoop.collect`),
then update the agent on a batch drawn from it (`ReplayLoop.learn`)."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
from torch import Tensor

from paco.agent import MultiTaskSAC
from paco.buffer import TaskReplayBuffer
from paco.envs import true_next_obs


def _no_mark(phase: str) -> None:
    pass


class ReplayLoop:
    """A vector env with one env per task, its replay buffer and its current observations.

    ``mark(phase)`` is called as each phase of a step ends (``env``, ``sample``), so that a
    caller that times its phases (`paco.train.PhaseClock`) sees them; by default nothing is.
    """

    def __init__(self, envs: gym.vector.VectorEnv, buffer: TaskReplayBuffer, obs: np.ndarray,
                 mark: Callable[[str], None] = _no_mark) -> None:
        self.envs = envs
        self.buffer = buffer
        self.obs = obs
        self.mark = mark

    def collect(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
        """Step every task's env with ``actions`` (T, A) and store the transitions, with the
        observation each one really led to; returns ``terminated``, ``truncated`` and
        ``info`` of the step."""
        next_obs, reward, terminated, truncated, info = self.envs.step(actions)
        self.mark("env")
        self.buffer.add(obs=self.obs, action=actions, reward=reward,
                        next_obs=true_next_obs(next_obs, info), done=terminated)
        self.obs = next_obs
        return terminated, truncated, info

    def learn(self, agent: MultiTaskSAC, batch_size: int,
              loss_scale: Tensor | None = None) -> dict[str, Tensor]:
        """One update of ``agent`` on ``batch_size`` transitions of every task; returns the
        update's statistics (`MultiTaskSAC.update`)."""
        batch = self.buffer.sample(batch_size)
        self.mark("sample")
        return agent.update(batch, loss_scale=loss_scale)
