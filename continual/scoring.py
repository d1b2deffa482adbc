"""Scoring compositional vectors on the new task by real rollouts, and the decision rules.

A point w is scored by deterministic episodes of the policy θ = Φ w. Every score of a stage
replays the same episodes (same goals, same resets), so scores are comparable across
candidates, CMA-ES generations and SAC evaluations.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from paco.config import EnvConfig
from paco.envs import env_rng_state, make_vector_env, restore_env_rng_state
from paco.evaluate import rollouts
from paco.nn import Actor


@dataclass(frozen=True, order=True)
class Score:
    """Success fraction over the scoring episodes, and their mean return (the tie-breaker).

    Scores compare by success first, then by return.
    """

    success: float
    ret: float

    def as_dict(self) -> dict[str, float]:
        return {"success": self.success, "return": round(self.ret, 4)}


def best_index(scores: list[Score]) -> int:
    """The best point: highest success; on a tie, the higher mean return; then the earliest.

    With zero success everywhere the return alone ranks the points, so the search still
    moves towards the task and growth starts from the most promising point.
    """
    if not scores:
        raise ValueError("no scores to choose from")
    return max(range(len(scores)), key=lambda i: (scores[i], -i))


def curve_point(steps: int, score: Score, w: Tensor) -> dict[str, Any]:
    """One point of a search or growth curve, as stored in extension.json."""
    return {"steps": steps, **score.as_dict(), "w": w.tolist()}


PointHook = Callable[[str, dict[str, Any]], None]
"""Called with the phase (``search`` or ``growth``) and each `curve_point` as it is made, so
that ``paco extend`` logs its curves while a stage runs."""


def reaches(success: float, threshold: float) -> bool:
    """The new task counts as solved when success >= threshold (so threshold 0 never grows)."""
    return success >= threshold


class Scorer:
    """Scores many w at once on copies of one task, one env copy per w.

    The copies are made with the run's seed, so their k-th episodes share a goal. Their goal
    generators are rewound before every call, and every reset uses the same seed, so each
    call replays the same ``episodes`` episodes. Those episodes skip the first ``episodes``
    goal draws, which are the ones the success tables (and ``paco eval``) use, so the search
    is reported on other episodes than it scored. (Meta-World draws each goal from the task's
    50 with replacement, so the two sets can share a goal by chance.) ``env_steps`` counts
    every step taken.
    """

    def __init__(self, task: str, env: EnvConfig, env_seed: int, episodes: int, reset_seed: int):
        self.task = task
        self.env_cfg = env
        self.env_seed = env_seed
        self.episodes = episodes
        self.reset_seed = reset_seed
        self.env_steps = 0
        self._envs: dict[int, tuple[gym.vector.VectorEnv, str]] = {}

    def _copies(self, n: int) -> tuple[gym.vector.VectorEnv, str]:
        if n not in self._envs:
            envs = make_vector_env([self.task] * n, self.env_cfg, self.env_seed)
            for _ in range(self.episodes):  # each reset draws the next goal
                envs.reset()
            self._envs[n] = (envs, env_rng_state(envs))
        return self._envs[n]

    @torch.inference_mode()
    def __call__(self, actor: Actor, ws: Tensor) -> list[Score]:
        """Scores of the points ``ws`` (N, K), in order."""
        n = ws.shape[0]
        envs, start = self._copies(n)
        restore_env_rng_state(envs, start)

        def policy(obs: np.ndarray) -> np.ndarray:
            return actor.deterministic(torch.as_tensor(obs, dtype=torch.float32)[:, None], ws)[:, 0].numpy()

        out = rollouts(policy, envs, self.episodes, [self.reset_seed] * n)
        self.env_steps += out.env_steps
        return [Score(float(s), float(r)) for s, r in zip(out.success, out.mean_return, strict=True)]

    def close(self) -> None:
        for envs, _ in self._envs.values():
            envs.close()
        self._envs.clear()
