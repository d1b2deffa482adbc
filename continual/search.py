"""Subspace search: a new task's w_new inside the span of Φ, with the actor's Φ frozen.

Both strategies first score the points the subspace already holds: each old task's w and
their mean. A new task that an old skill already solves is then found with no training.
``gradient`` continues with SAC on the new task, training w_new (and the task's own critic);
``cmaes`` continues with CMA-ES over the K numbers of w_new, scored by rollouts.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cma
import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from continual.options import ExtendOptions
from continual.progress import evaluation, masked_note, phase
from continual.sac import NewTaskCritic, TaskLearner, task_view
from continual.scoring import PointHook, Score, Scorer, best_index, curve_point, reaches
from paco.agent import MultiTaskSAC
from paco.checkpoint import first_non_finite
from paco.nn import Actor


@dataclass
class SearchResult:
    """The best point found, and what the search learned on the way."""

    actor: Actor
    """The frozen actor the search ran with (bit-identical to the checkpoint's)."""
    critic: nn.Module | None
    """The new task's critic as the gradient search trained it (a `NewTaskCritic`, or the
    copy of the shared critic with ``search_start="candidate"``); None when no SAC ran."""
    w: Tensor
    score: Score
    log_alpha: float
    candidates: list[dict[str, Any]]
    curve: list[dict[str, Any]]
    steps: int = 0
    updates: int = 0
    extreme: int = 0
    learner: TaskLearner | None = None
    diverged_at: int | None = None
    gave_up_at: int | None = None
    """The step at which a gradient search stopped for ``search_patience``; None if it did not."""
    rose_at: int = 0
    """The step at which the best success last rose (0: the candidates')."""
    stats: dict[str, Any] = field(default_factory=dict)

    def improve(self, w: Tensor, score: Score, step: int) -> None:
        """Keep (w, score) if it beats the best so far."""
        if score.success > self.score.success:
            self.rose_at = step
        if score > self.score:
            self.w, self.score = w, score

    def stalled(self, step: int, patience: int) -> bool:
        """Whether the best success has not risen for ``patience`` env steps (0: never)."""
        return 0 < patience <= step - self.rose_at


def candidates(agent: MultiTaskSAC, tasks: list[str]) -> tuple[list[str], Tensor, Tensor]:
    """Names, points (T+1, K) and log temperatures (T+1,) of the subspace's own candidates:
    each old task's w and log α, then their means."""
    w, log_alpha = agent.composition.detach(), agent.log_alpha.detach()
    names = [f"w of {t}" for t in tasks] + ["mean of the old w"]
    return (names, torch.cat([w, w.mean(0, keepdim=True)]),
            torch.cat([log_alpha, log_alpha.mean(0, keepdim=True)]))


def search(agent: MultiTaskSAC, tasks: list[str], opts: ExtendOptions, scorer: Scorer,
           make_learner: Callable[[], TaskLearner], bar: tqdm, on_point: PointHook) -> SearchResult:
    """Score the candidates, then search from the best of them unless it already reaches
    the threshold (or ``search_steps`` is 0); each point of its curve goes to ``on_point``."""
    actor = copy.deepcopy(agent.actor).requires_grad_(False)  # Φ stays as it is
    names, ws, log_alphas = candidates(agent, tasks)
    scores = scorer(actor, ws)
    best = best_index(scores)
    result = SearchResult(
        actor=actor, critic=None, w=ws[best], score=scores[best],
        log_alpha=(math.log(agent.cfg.init_alpha) if opts.search_start == "fresh"
                   else float(log_alphas[best])),
        candidates=[{"name": n, "chosen": i == best, **s.as_dict(), "w": w.tolist()}
                    for i, (n, s, w) in enumerate(zip(names, scores, ws, strict=True))],
        curve=[curve_point(0, scores[best], ws[best])],
    )
    on_point("search", result.curve[0])
    phase(bar, f"candidates scored: best is {names[best]}, success {result.score.success:.2f}, "
               f"return {result.score.ret:.1f}")
    if reaches(result.score.success, opts.threshold) or opts.search_steps == 0:
        return result
    phase(bar, f"{opts.search} search started ({opts.search_steps} env steps at most)")
    if opts.search == "gradient":
        _gradient(agent, result, opts, scorer, make_learner(), bar, on_point)
    else:
        _cmaes(agent, result, opts, scorer, bar, on_point)
    assert not any(p.requires_grad for p in actor.parameters()), "Φ was unfrozen"
    phase(bar, f"search finished after {result.steps} env steps: best success "
               f"{result.score.success:.2f}, return {result.score.ret:.1f}"
               + masked_note(result.stats))
    return result



def _gradient(agent: MultiTaskSAC, result: SearchResult, opts: ExtendOptions, scorer: Scorer,
              learner: TaskLearner, bar: tqdm, on_point: PointHook) -> None:
    """SAC on the new task: the actor trains w_new only, with a critic of the task's own
    (new, or a copy of the shared one: ``opts.search_start``)."""
    critic = (NewTaskCritic(agent.cfg) if opts.search_start == "fresh"
              else copy.deepcopy(agent.critic).requires_grad_(True))
    view = task_view(agent.cfg, result.actor, critic, result.w, result.log_alpha)

    def evaluate(step: int) -> bool:
        if first_non_finite(view.state_dict()):
            result.diverged_at = step
            return True
        w = view.composition.detach()[0].clone()
        score = scorer(result.actor, w[None])[0]
        result.curve.append(curve_point(step, score, w))
        on_point("search", result.curve[-1])
        result.improve(w, score, step)
        evaluation(bar, f"search step {step}: success {score.success:.2f}, "
                        f"best {result.score.success:.2f}")
        if result.stalled(step, opts.search_patience):
            result.gave_up_at = step
            phase(bar, f"search gave up at step {step}: its best success, "
                       f"{result.score.success:.2f}, has not risen since step {result.rose_at} "
                       f"(extend.search_patience {opts.search_patience})")
            return True
        return reaches(score.success, opts.threshold)

    result.steps = learner.run(view, opts.search_steps, opts.eval_every, evaluate, bar)
    result.updates = learner.updates
    result.learner = learner
    result.stats = learner.log.summary()
    if result.diverged_at is None:
        result.critic = critic
        result.log_alpha = float(view.log_alpha.detach()[0])
        result.extreme = int(view.extreme_counts[0])


def _ranks(scores: list[Score]) -> list[float]:
    """CMA-ES fitness to minimise: 0 for the best point, 1 for the next (ties as in
    `best_index`). CMA-ES only uses the ranking, so nothing is lost."""
    order = sorted(range(len(scores)), key=lambda i: (scores[i], -i), reverse=True)
    fitness = [0.0] * len(scores)
    for rank, i in enumerate(order):
        fitness[i] = float(rank)
    return fitness


def _cmaes(agent: MultiTaskSAC, result: SearchResult, opts: ExtendOptions, scorer: Scorer,
           bar: tqdm, on_point: PointHook) -> None:
    """CMA-ES over w_new from the best candidate; one generation costs popsize rollouts of
    ``eval_episodes`` episodes, and no generation starts that would overrun the budget."""
    sigma0 = max(float(agent.composition.detach().std(correction=0)), 0.1)
    es = cma.CMAEvolutionStrategy(result.w.tolist(), sigma0,
                                  {"seed": opts.seed + 1, "verbose": -9})
    cost = es.popsize * scorer.episodes * scorer.env_cfg.episode_length
    result.stats = {"sigma0": sigma0, "popsize": es.popsize, "generations": 0}
    while result.steps + cost <= opts.search_steps:
        xs = es.ask()
        ws = torch.as_tensor(np.asarray(xs), dtype=torch.float32)
        before = scorer.env_steps
        scores = scorer(result.actor, ws)
        es.tell(xs, _ranks(scores))
        result.steps += scorer.env_steps - before
        result.stats["generations"] += 1
        best = best_index(scores)
        result.curve.append(curve_point(result.steps, scores[best], ws[best]))
        on_point("search", result.curve[-1])
        result.improve(ws[best], scores[best], result.steps)
        bar.update(scorer.env_steps - before)
        evaluation(bar, f"cmaes generation {result.stats['generations']} ({result.steps} steps): "
                        f"success {scores[best].success:.2f}, best {result.score.success:.2f}")
        if reaches(result.score.success, opts.threshold):
            break
