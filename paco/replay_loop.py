"""One step of off-policy training, shared by ``paco train`` and ``paco extend``'s stages: act
in every task's env and store the transitions in the replay buffer (`ReplayLoop.collect`),
then update the agent on a batch drawn from it (`ReplayLoop.learn`). `ReplayLoop.collect` can
also run other work, such as the update, while the envs step (``beside``)."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import gymnasium as gym
import numpy as np
from torch import Tensor

from paco.agent import MultiTaskSAC
from paco.buffer import TaskReplayBuffer
from paco.env_worker import WorkerVectorEnv
from paco.envs import true_next_obs
from paco.fastpath import flush_subnormals

EnvStep = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]
"""What a vector env's ``step`` returns: observations, rewards, terminated, truncated, info."""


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
        self._worker: ThreadPoolExecutor | None = None

    def collect(self, actions: np.ndarray,
                beside: Callable[[], object] | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
        """Step every task's env with ``actions`` (T, A) and store the transitions, with the
        observation each one really led to; returns ``terminated``, ``truncated`` and
        ``info`` of the step. ``beside``, if given, runs while the envs step, before the
        transitions are stored (so a batch it draws holds none of this step's)."""
        step = self.envs.step(actions) if beside is None else self._step_beside(actions, beside)
        next_obs, reward, terminated, truncated, info = step
        self.mark("env")
        self.buffer.add(obs=self.obs, action=actions, reward=reward,
                        next_obs=true_next_obs(next_obs, info), done=terminated)
        self.obs = next_obs
        return terminated, truncated, info

    def _step_beside(self, actions: np.ndarray, beside: Callable[[], object]) -> EnvStep:
        """``envs.step(actions)`` while ``beside()`` runs in this thread: async envs step in
        their own process(es), others in a worker thread (MuJoCo's step releases the GIL)."""
        if isinstance(self.envs, (gym.vector.AsyncVectorEnv, WorkerVectorEnv)):
            self.envs.step_async(actions)
            finish: Callable[[], EnvStep] = self.envs.step_wait
        else:
            if self._worker is None:  # subnormals flush in the worker too, as in this thread
                self._worker = ThreadPoolExecutor(1, "paco-envs", initializer=flush_subnormals)
            finish = self._worker.submit(self.envs.step, actions).result
        try:
            beside()
        finally:
            step = finish()  # even if beside failed: the envs are never left mid-step
        return step

    def close(self) -> None:
        """Close the envs and the worker thread that stepped them, if one did."""
        if self._worker is not None:
            self._worker.shutdown()
        self.envs.close()

    def learn(self, agent: MultiTaskSAC, batch_size: int,
              loss_scale: Tensor | None = None) -> dict[str, Tensor]:
        """One update of ``agent`` on ``batch_size`` transitions of every task; returns the
        update's statistics (`MultiTaskSAC.update`)."""
        batch = self.buffer.sample(batch_size)
        self.mark("sample")
        return agent.update(batch, loss_scale=loss_scale)
