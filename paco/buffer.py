"""A replay buffer of preallocated tensors, one slot row per task, sampled balanced by task.

Every vector-env step adds one transition for every task, so all tasks share one write
pointer. A batch draws the same number of samples from each task and comes out grouped by
task, ``(T, B, ...)``, ready for the compositional layers. No Python loop over tasks.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

FIELDS = ("obs", "action", "reward", "next_obs", "done")


class TaskReplayBuffer:
    def __init__(
        self,
        num_tasks: int,
        capacity_per_task: int,
        obs_dim: int,
        action_dim: int,
        device: torch.device | str = "cpu",
    ) -> None:
        if capacity_per_task < 1:
            raise ValueError("capacity_per_task must be >= 1")
        self.num_tasks = num_tasks
        self.capacity = capacity_per_task
        self.device = torch.device(device)
        shapes = {
            "obs": (obs_dim,),
            "action": (action_dim,),
            "reward": (),
            "next_obs": (obs_dim,),
            "done": (),
        }
        self.data = {
            k: torch.zeros((num_tasks, capacity_per_task, *s), device=self.device)
            for k, s in shapes.items()
        }
        self._widths = [math.prod(s) for s in shapes.values()]
        self.pos = 0
        self.size = 0

    def add(self, **transition: Tensor | np.ndarray) -> None:
        """Store one transition per task; each field leads with T.

        NumPy fields (what the trainer passes) are packed into one array first, so that a
        step costs one host-to-device copy rather than one per field.
        """
        if all(isinstance(transition[k], np.ndarray) for k in FIELDS):
            t = self.num_tasks
            packed = np.concatenate(
                [np.asarray(transition[k], np.float32).reshape(t, -1) for k in FIELDS], axis=1)
            parts = torch.from_numpy(packed).to(self.device).split(self._widths, dim=1)
            transition = {k: part.reshape(t, *self.data[k].shape[2:])
                          for k, part in zip(FIELDS, parts, strict=True)}
        for k in FIELDS:
            self.data[k][:, self.pos] = torch.as_tensor(
                transition[k], dtype=torch.float32, device=self.device
            )
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, per_task: int, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """``per_task`` transitions from every task, uniformly within each task's history."""
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        idx = torch.randint(
            0, self.size, (self.num_tasks, per_task), device=self.device, generator=generator
        )
        rows = torch.arange(self.num_tasks, device=self.device)[:, None]
        return {k: v[rows, idx] for k, v in self.data.items()}

    def state_dict(self) -> dict[str, object]:
        n = self.size
        return {"data": {k: v[:, :n].clone() for k, v in self.data.items()}, "pos": self.pos,
                "size": n, "capacity": self.capacity}

    def load_state_dict(self, state: dict) -> None:
        if state["capacity"] != self.capacity:
            raise ValueError("replay buffer capacity differs from the saved one")
        n = state["size"]
        for k, v in state["data"].items():
            self.data[k][:, :n] = v.to(self.device)
        self.pos, self.size = state["pos"], n
