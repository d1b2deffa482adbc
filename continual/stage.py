"""One stage: learn one new task by subspace search, then decide, then grow Φ if needed.

Decisions:

- ``subspace``: the best point's success reached the threshold; Φ is unchanged and W gains
  the row w_new.
- ``grown``: it did not; ``--grow-groups`` new groups are added and trained for the new task.
- ``subspace-below-threshold``: it did not, but growth is off (``--grow-groups 0``); the best
  point is kept anyway.
- ``finetuned`` (``--method finetune``, the baseline with nothing protected): Φ and w_new
  train together on the new task from the best candidate, so the old tasks' policies change.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import Tensor, nn
from tqdm import tqdm

from continual.growth import freeze_old_groups, grow, old_groups_equal, with_old_groups
from continual.options import ExtendOptions
from continual.progress import evaluation, masked_note, phase
from continual.sac import NewTaskCritic, TaskLearner, snapshot, task_view
from continual.scoring import PointHook, Score, Scorer, curve_point, reaches
from continual.search import SearchResult, search
from paco.agent import AgentParts, MultiTaskSAC, build_actor
from paco.checkpoint import first_non_finite
from paco.envs import ACTION_DIM, OBS_DIM


@dataclass
class GrowthResult:
    view: MultiTaskSAC
    """The one-task view, restored to its best evaluated point."""
    score: Score
    curve: list[dict[str, Any]]
    steps: int
    updates: int
    diverged_at: int | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    """The growth's `UpdateLog` summary: updates, masked updates, critic loss at start and end."""


@dataclass
class StageOutcome:
    agent: MultiTaskSAC
    """The extended agent: the old tasks, then the new one."""
    decision: str
    found: SearchResult
    growth: GrowthResult | None

    @property
    def steps(self) -> int:
        """Env steps spent learning (search and growth; evaluations not counted)."""
        return self.found.steps + (self.growth.steps if self.growth else 0)

    @property
    def updates(self) -> int:
        return self.found.updates + (self.growth.updates if self.growth else 0)


def learn_task(agent: MultiTaskSAC, tasks: list[str], opts: ExtendOptions, scorer: Scorer,
               make_learner: Callable[[], TaskLearner], bar: tqdm,
               on_point: PointHook) -> StageOutcome:
    """Search the subspace for the new task, decide, grow if needed; the old agent is left as
    it was. Each point of the search and growth curves goes to ``on_point`` as it is made."""
    if opts.method == "finetune":
        return _finetune(agent, tasks, opts, scorer, make_learner, bar, on_point)
    found = search(agent, tasks, opts, scorer, make_learner, bar, on_point)
    solved = reaches(found.score.success, opts.threshold)
    if solved or opts.grow_groups == 0:
        decision = "subspace" if solved else "subspace-below-threshold"
        if not old_groups_equal(agent.actor, found.actor):
            raise RuntimeError("the subspace search changed Φ")
        new = assemble(agent, found.actor, agent.critic, agent.critic_target,
                       found.w, found.log_alpha, found.extreme)
        return StageOutcome(new, decision, found, None)
    growth = _grow_and_train(agent, found, opts, scorer, make_learner, bar, on_point)
    view = growth.view
    if not (old_groups_equal(agent.actor, view.actor) and old_groups_equal(agent.critic, view.critic)):
        raise RuntimeError("training the new groups changed the old groups")
    new = assemble(agent, view.actor, view.critic,
                   with_old_groups(agent.critic_target, view.critic_target),
                   view.composition.detach()[0], float(view.log_alpha.detach()[0]),
                   int(view.extreme_counts[0]))
    return StageOutcome(new, "grown", found, growth)


def _grow_and_train(agent: MultiTaskSAC, found: SearchResult, opts: ExtendOptions,
                    scorer: Scorer, make_learner: Callable[[], TaskLearner],
                    bar: tqdm, on_point: PointHook) -> GrowthResult:
    """Add the new groups, start w_new one-hot on the first of them, train with SAC with the
    old groups frozen, and keep the best evaluated point.

    The actor's new groups start as ``opts.grow_init`` says: freshly drawn, or Φ composed at
    the best subspace point (to float rounding). The critic's are the new task's own critic
    as the gradient search trained it (composed at the best point if it was a copy of the
    shared critic) or freshly drawn (a fresh one also where no gradient search ran), or the
    shared critic at the best point, as
    ``opts.grow_critic`` says. The temperature
    restarts or continues as ``opts.grow_alpha`` says."""
    k, groups = agent.cfg.num_groups, opts.grow_groups
    if opts.grow_init == "best":
        actor = grow(agent.actor, found.w, groups)
    else:  # a one-group actor drawn as the agent's was, used with the code [1]
        fresh = build_actor(replace(agent.cfg, num_groups=1), 1, OBS_DIM, ACTION_DIM)
        actor = grow(agent.actor, torch.ones(1), groups, source=fresh)
    searched = found.critic if opts.grow_critic == "search" else None
    if opts.grow_critic == "shared":
        critic = grow(agent.critic, found.w, groups)
    elif isinstance(searched, NewTaskCritic) or searched is None:
        own = (searched or NewTaskCritic(agent.cfg)).critic  # one group, used with code [1]
        critic = grow(agent.critic, torch.ones(1), groups, source=own)
    else:  # the search trained a copy of the shared critic: its composition at the best w
        critic = grow(agent.critic, found.w, groups, source=searched)
    w = torch.zeros(k + groups)
    w[k] = 1.0
    log_alpha = found.log_alpha if opts.grow_alpha == "search" else math.log(agent.cfg.init_alpha)
    freeze_old_groups(actor, k)
    freeze_old_groups(critic, k)
    # one-hot w_new: the new groups alone learn, as a network from scratch
    view = task_view(agent.cfg, actor, critic, w, log_alpha, learns_w=opts.grow_w == "learned")

    steps = opts.grow_steps + (opts.search_steps - found.steps if found.gave_up_at else 0)
    return _train_view(view, found, steps, opts, scorer, make_learner, bar, on_point,
                       f"growth started: K {k} -> {k + groups}", "the new groups", "growth")


def _finetune(agent: MultiTaskSAC, tasks: list[str], opts: ExtendOptions, scorer: Scorer,
              make_learner: Callable[[], TaskLearner], bar: tqdm,
              on_point: PointHook) -> StageOutcome:
    """The fine-tuning baseline: score the candidates as the search does, then train all of Φ
    (actor and critic) and w_new on the new task from the best one, for the stage's whole
    budget, with a fresh temperature. Nothing protects the old tasks; K does not change."""
    found = search(agent, tasks, replace(opts, search_steps=0), scorer, make_learner, bar,
                   on_point)
    view = task_view(agent.cfg, _trainable_copy(agent.actor), _trainable_copy(agent.critic),
                     found.w, math.log(agent.cfg.init_alpha))
    k = agent.cfg.num_groups
    tuned = _train_view(view, found, opts.budget, opts, scorer, make_learner, bar, on_point,
                        f"fine-tuning started: K {k}", "all of Φ and w_new", "finetune")
    new = assemble(agent, tuned.view.actor, tuned.view.critic, tuned.view.critic_target,
                   tuned.view.composition.detach()[0], float(tuned.view.log_alpha.detach()[0]),
                   int(tuned.view.extreme_counts[0]))
    return StageOutcome(new, "finetuned", found, tuned)


def _train_view(view: MultiTaskSAC, found: SearchResult, steps: int, opts: ExtendOptions,
                scorer: Scorer, make_learner: Callable[[], TaskLearner], bar: tqdm,
                on_point: PointHook, started: str, what: str, name: str) -> GrowthResult:
    """SAC on ``view`` for ``steps`` env steps after the search's, evaluated every
    ``eval_every``; the view ends restored to its best evaluated point. ``started`` and
    ``what`` word the progress line, ``name`` the phase in the curve hook and its lines."""
    w = view.composition.detach()[0].clone()
    start = scorer(view.actor, w[None])[0]
    out = GrowthResult(view, start, [curve_point(found.steps, start, w)], 0, 0)
    on_point("growth", out.curve[0])
    phase(bar, f"{started}, success {start.success:.2f} at the start; SAC on {what} for "
               f"{steps} env steps")
    best_state = snapshot(view)

    def evaluate(step: int) -> bool:
        nonlocal best_state
        if first_non_finite(view.state_dict()):
            out.diverged_at = step
            return True
        w_now = view.composition.detach()[0].clone()
        score = scorer(view.actor, w_now[None])[0]
        out.curve.append(curve_point(found.steps + step, score, w_now))
        on_point("growth", out.curve[-1])
        if score > out.score:
            out.score, best_state = score, snapshot(view)
        evaluation(bar, f"{name} step {step}: success {score.success:.2f}, "
                        f"best {out.score.success:.2f}")
        return False

    if steps:
        learner = found.learner or make_learner()
        updates_before = learner.updates
        out.steps = learner.run(view, steps, opts.eval_every, evaluate, bar)
        out.updates = learner.updates - updates_before
        out.stats = learner.log.summary()
    view.load_state_dict(best_state)
    phase(bar, f"{name} finished after {out.steps} env steps: best success "
               f"{out.score.success:.2f}" + masked_note(out.stats))
    return out


@torch.no_grad()
def assemble(agent: MultiTaskSAC, actor: nn.Module, critic: nn.Module, target: nn.Module,
             w: Tensor, log_alpha: float, extreme: int) -> MultiTaskSAC:
    """The agent for the old tasks plus one: W gets zero columns for the new groups (old
    tasks) and the row w (new task). Its networks are copies of the ones given, every
    parameter trainable (a later stage or ``paco train`` decides what learns)."""
    k_new = w.numel()
    old_w = agent.composition.detach()
    pad = torch.zeros(old_w.shape[0], k_new - old_w.shape[1])
    parts = AgentParts(
        actor=_trainable_copy(actor),
        critic=_trainable_copy(critic),
        critic_target=copy.deepcopy(target),
        composition=torch.cat([torch.cat([old_w, pad], 1), w.detach()[None]]),
        log_alpha=torch.cat([agent.log_alpha.detach(), torch.tensor([log_alpha])]),
        extreme_counts=torch.cat([agent.extreme_counts, torch.tensor([extreme])]),
    )
    cfg = replace(agent.cfg, num_groups=k_new)
    return MultiTaskSAC(cfg, agent.num_tasks + 1, OBS_DIM, ACTION_DIM, parts)


def _trainable_copy(module: nn.Module) -> nn.Module:
    """A copy of ``module`` with every parameter requiring grad, and none of its gradient
    hooks (the freezing of old groups is a stage's, not the agent's)."""
    return copy.deepcopy(module).requires_grad_(True)
