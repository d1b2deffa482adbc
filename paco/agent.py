"""Multi-task SAC with compositional networks (PaCo) and its stabilisation scheme (A.2.4).

The actor and the twin critics are MLPs of compositional layers. One composition table
W (T × K) holds a row w_τ per task and is shared by all three networks; it has its own Adam
optimiser. Every tensor in an update is batched by task: observations are ``(T, B, 39)``.

Two settings make the paper's variants. ``agent.network``: ``compositional`` (PaCo) or
``onehot``, the Multi-Task SAC baseline, one plain MLP with the task one-hot in its input
(W is then the fixed identity). ``agent.extreme_loss``: ``mask_reset`` masks tasks whose loss
exceeds ε out of the update and resets their w to a random convex combination of the
healthy tasks' w; ``mask`` only masks; ``off`` does neither. Speed code (acting in NumPy,
threads, CUDA graphs) lives in `paco.fastpath`.
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from paco.config import AgentConfig
from paco.fastpath import NumpyActor, flush_subnormals, threads_for
from paco.nn import NETWORKS, Actor, CompositionalLinear, GroupInit, TwinCritic
from paco.pair import in_pair

ACTION_LOW, ACTION_HIGH = -1.0, 1.0
"""The bounds of every action dimension (the tanh-Gaussian's, and Meta-World's)."""
TARGET_ENTROPY_MIN_PROB = 0.1
"""ALF's ``calc_default_target_entropy(spec, min_prob=0.1)``: ``target_entropy = auto``
supposes each action dimension's probability concentrates on 0.1 of its range."""
CRITIC_SHARE = 0.5
"""The critic loss's weight in the ``total`` extreme-loss test. The official code samples
sequences of two steps (``mini_batch_length=2``); its TD loss is zero on the second step
(ALF's ``TDLoss`` pads it), while the actor and α losses count on both, and each task's
loss is averaged over both steps before the ε test. paco's batch is of single steps."""
PROJECTION_GAIN = 0.3
"""The official actor output layers' ``projection_output_init_gain``."""
CRITIC_OUTPUT_BOUND = 0.003
"""The official critic output layer's weights: uniform in ±0.003."""
TRUNCATED_NORMAL_STD = 0.87962566
"""The std of N(0, 1) truncated to ±2, by which ALF's variance-scaling init divides."""
MASKED_STREAK_WARNING = 1000
"""Consecutive masked updates of a task after which `paco train` and `paco extend` warn that
it is not learning."""
def composition_width(cfg: AgentConfig, num_tasks: int) -> int:
    """W's columns: K where the network learns W, else T (W is the identity: one-hot codes)."""
    return cfg.num_groups if NETWORKS[cfg.network].learned_w else num_tasks


def build_network(cfg: AgentConfig, num_tasks: int, in_dim: int, out_dim: int,
                  role: str) -> nn.Module:
    """The ``actor`` or a ``critic`` network of ``cfg.network`` (see `paco.nn.NETWORKS`),
    initialised per ``cfg.init``."""
    spec = NETWORKS[cfg.network]
    net = spec.build(in_dim, list(cfg.hidden), out_dim, composition_width(cfg, num_tasks))
    if cfg.init == "official":
        official_init(spec.layers(net), role)
    return net


def _xavier_uniform(weight: Tensor) -> None:
    nn.init.xavier_uniform_(weight)


def _fan_in_uniform(weight: Tensor) -> None:
    """ALF's variance scaling with gain √(1/3), fan_in, uniform: U(±1/√fan_in)."""
    bound = 1.0 / math.sqrt(weight.shape[0])
    weight.uniform_(-bound, bound)


def _critic_output(weight: Tensor) -> None:
    weight.uniform_(-CRITIC_OUTPUT_BOUND, CRITIC_OUTPUT_BOUND)


def _projection(weight: Tensor) -> None:
    """ALF's default variance scaling at gain 0.3: N(0, 1) truncated to ±2, scaled so that
    the std is 0.3/√fan_in."""
    std = PROJECTION_GAIN / math.sqrt(weight.shape[0])
    nn.init.trunc_normal_(weight, a=-2.0, b=2.0).mul_(std / TRUNCATED_NORMAL_STD)


OFFICIAL_WEIGHTS: dict[str, tuple[Callable[[Tensor], None], Callable[[Tensor], None]]] = {
    "actor": (_xavier_uniform, _projection),
    "critic": (_fan_in_uniform, _critic_output),
}
"""Per network, how the official code draws the weights ``(in, out)`` of its hidden layers
and of its output layer (ActorDistributionCompositionalNetwork, CriticCompositionalNetwork,
CompositionalNormalProjectionNetwork). Every bias starts at 0."""


def _zero_bias(draw: Callable[[Tensor], None]) -> GroupInit:
    def init(weight: Tensor, bias: Tensor) -> None:
        draw(weight)
        bias.zero_()
    return init


def official_init(layers: list[nn.Module], role: str) -> None:
    """Re-draw a network's ``layers`` (of the ``actor`` or a ``critic``) as the official code
    initialises them; each compositional layer still draws one group and copies it K times
    (A.2.1)."""
    hidden, output = OFFICIAL_WEIGHTS[role]
    for i, layer in enumerate(layers):
        init = _zero_bias(output if i == len(layers) - 1 else hidden)
        if isinstance(layer, CompositionalLinear):
            layer.reset_parameters(init)
        else:
            with torch.no_grad():
                init(layer.weight.T, layer.bias)  # nn.Linear stores (out, in)


def target_entropy_of(setting: float | str, action_dim: int) -> float:
    """The SAC target entropy: a number as it is; ``auto``, ALF's default for actions in
    [ACTION_LOW, ACTION_HIGH]^action_dim, Σ over dims of log(high - low) + log(min_prob)."""
    if setting == "auto":
        width = ACTION_HIGH - ACTION_LOW
        return action_dim * (math.log(width) + math.log(TARGET_ENTROPY_MIN_PROB))
    return float(setting)


def initial_composition(num_tasks: int, num_groups: int, how: str) -> Tensor:
    """W's first value (``agent.composition_init``), one N(0, 1) draw either way.

    ``normal`` keeps the draw, as the official TaskEncodingNetwork does; with the groups
    identical, task τ then starts from θ = (Σ_k w_τk) V, so the tasks start at different
    scales of one network. ``row_sum_one`` re-centres each row to sum to 1: every task then
    starts from θ = V, while the rows still differ, so the groups get different gradients.
    """
    noise = torch.randn(num_tasks, num_groups)
    if how == "normal":
        return noise
    return noise - noise.mean(1, keepdim=True) + 1 / num_groups


@contextlib.contextmanager
def _frozen(module: nn.Module) -> Iterator[None]:
    """Parameters that do not require grad inside the block, as they were after it."""
    params = [p for p in module.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


@dataclass(frozen=True)
class Kept:
    """The tasks whose losses count in an update, and the samples they hold (at least one
    task's, so that a loss over them is never 0/0)."""

    tasks: Tensor
    """(T,) bool."""
    samples: Tensor

    def only(self, x: Tensor) -> Tensor:
        """``x`` (T, ...) with the other tasks' entries zeroed. Applied before any square or
        product, so an exploded task's inf/NaN never reaches the backward pass: its gradient
        is exactly zero."""
        return torch.where(self.tasks.view(-1, *[1] * (x.dim() - 1)), x, 0)


@dataclass(frozen=True)
class TDErrors:
    """The twin critics' TD errors on a batch, and the statistics reported of them."""

    errors: tuple[Tensor, Tensor]
    """Q_i(s, a) - target, (T, B) each."""
    loss_per_task: Tensor
    """(T,) mean over the batch of err1² + err2², detached."""
    q_mean: Tensor
    """(T,) mean of (Q1 + Q2) / 2, detached."""


@dataclass
class AgentParts:
    """What an agent is made of: the actor, the twin critic (and its target, by default a
    copy of it), W (T × K), the temperatures as log α (T,), and the extreme-loss counts.

    `paco extend` builds its agents from parts: a one-task view over frozen or grown
    networks, and the extended agent after a stage. The agent's optimisers cover the
    parameters that require grad, and W only if ``learns_w``.
    """

    actor: Actor
    critic: nn.Module
    composition: Tensor
    log_alpha: Tensor
    critic_target: nn.Module | None = None
    learns_w: bool = True
    extreme_counts: Tensor | None = None


def build_actor(cfg: AgentConfig, num_tasks: int, obs_dim: int, action_dim: int) -> Actor:
    """A new actor, drawn as ``cfg`` says (``cfg.init``)."""
    return Actor(build_network(cfg, num_tasks, obs_dim, 2 * action_dim, "actor"), action_dim,
                 cfg.std_transform)


def build_critic(cfg: AgentConfig, num_tasks: int, obs_dim: int, action_dim: int) -> TwinCritic:
    """A new twin critic, drawn as ``cfg`` says."""
    critic_in = obs_dim + action_dim
    return TwinCritic(build_network(cfg, num_tasks, critic_in, 1, "critic"),
                      build_network(cfg, num_tasks, critic_in, 1, "critic"))


def new_parts(cfg: AgentConfig, num_tasks: int, obs_dim: int, action_dim: int) -> AgentParts:
    """The parts of a new agent: networks drawn as ``cfg`` says, W as
    ``cfg.composition_init`` says (the identity for a one-hot network), α = ``init_alpha``."""
    actor = build_actor(cfg, num_tasks, obs_dim, action_dim)
    critic = build_critic(cfg, num_tasks, obs_dim, action_dim)
    if NETWORKS[cfg.network].learned_w:
        composition = initial_composition(num_tasks, cfg.num_groups, cfg.composition_init)
    else:
        composition = torch.eye(num_tasks)
    return AgentParts(actor, critic, composition,
                      torch.full((num_tasks,), math.log(cfg.init_alpha)))


class MultiTaskSAC(nn.Module):
    """The agent: networks, composition table W, per-task temperatures, and the update."""

    def __init__(self, cfg: AgentConfig, num_tasks: int, obs_dim: int, action_dim: int,
                 parts: AgentParts | None = None) -> None:
        """A new agent, drawn as ``cfg`` says, or one built from ``parts`` (`paco extend`)."""
        super().__init__()
        flush_subnormals()  # also in a thread other than the one that imported paco
        self.cfg = cfg
        self.num_tasks = num_tasks
        self.obs_dim = obs_dim
        self.target_entropy = target_entropy_of(cfg.target_entropy, action_dim)
        parts = parts or new_parts(cfg, num_tasks, obs_dim, action_dim)
        self.actor = parts.actor
        self.critic = parts.critic
        target = parts.critic_target
        self.critic_target = (copy.deepcopy(parts.critic) if target is None
                              else target).requires_grad_(False)
        if NETWORKS[cfg.network].learned_w:
            self.composition = nn.Parameter(parts.composition, requires_grad=parts.learns_w)
        else:
            self.register_buffer("composition", parts.composition)
        self.log_alpha = nn.Parameter(parts.log_alpha)
        extreme = parts.extreme_counts
        self.register_buffer("extreme_counts", torch.zeros(num_tasks, dtype=torch.long)
                             if extreme is None else extreme)
        # Consecutive extreme updates per task, and the longest run since it was last read:
        # a task masked on every update learns nothing, and the trainers report it.
        zeros = torch.zeros(num_tasks, dtype=torch.long)
        self.register_buffer("extreme_streak", zeros, persistent=False)
        self.register_buffer("longest_extreme_streak", zeros.clone(), persistent=False)
        self.make_optimizers()
        self.numpy_actor = NumpyActor(self.actor_and_w, NETWORKS[cfg.network], obs_dim)

    def actor_and_w(self) -> tuple[Actor, Tensor]:
        """The actor and W as they are now (`NumpyActor` reads them)."""
        return self.actor, self.composition

    @property
    def masks_extremes(self) -> bool:
        return self.cfg.extreme_loss in ("mask_reset", "mask")

    @property
    def resets_extremes(self) -> bool:
        return self.cfg.extreme_loss == "mask_reset"

    def is_extreme(self, loss_per_task: Tensor) -> Tensor:
        """The extreme-loss test (A.2.4), per task: the loss passes ε, or is not finite.

        With ε = ∞ (``paco extend``'s one-task stages) only NaN and infinite losses are.
        """
        return ~torch.isfinite(loss_per_task) | (loss_per_task > self.cfg.extreme_loss_threshold)

    def keep(self, extreme: Tensor, batch_size: int) -> Kept:
        """The tasks whose losses count: all but the extreme ones, where ``extreme_loss``
        masks; every mask in the update is applied through this."""
        tasks = ~extreme if self.masks_extremes else torch.ones_like(extreme)
        return Kept(tasks, tasks.sum().clamp(min=1) * batch_size)

    def make_optimizers(self) -> None:
        """(Re)build the Adam optimisers over the parameters that currently require grad."""
        cfg = self.cfg

        def adam(params, lr):
            params = [p for p in params if p.requires_grad]
            # fused: one kernel per step instead of ~10 per tensor; PaCo holds K times the
            # parameters of a plain MLP, so its Adam is memory-bound and this matters.
            return torch.optim.Adam(params, lr=lr, fused=True) if params else None

        self.actor_opt = adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_opt = adam(self.critic.parameters(), cfg.critic_lr)
        self.alpha_opt = adam([self.log_alpha], cfg.alpha_lr)
        comp = [self.composition] if isinstance(self.composition, nn.Parameter) else []
        self.composition_opt = adam(comp, cfg.composition_lr)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        named = {
            "actor": self.actor_opt,
            "critic": self.critic_opt,
            "alpha": self.alpha_opt,
            "composition": self.composition_opt,
        }
        return {k: v for k, v in named.items() if v is not None}

    # ------------------------------------------------------------------ acting

    @torch.inference_mode()
    def act(self, obs: Tensor, deterministic: bool = False, noise: Tensor | None = None) -> Tensor:
        """Actions ``(T, B, A)`` for observations ``(T, B, obs_dim)``, one row per task.

        The same draw as ``actor.sample`` (or ``actor.deterministic``), without its log-prob;
        ``noise`` (the standard normal draw, shaped like the actions) defaults to torch's.
        """
        with threads_for(obs, max(self.cfg.hidden)):
            mean, log_std = self.actor(obs, self.composition)
            if deterministic:
                return torch.tanh(mean)
            eps = torch.randn_like(mean) if noise is None else noise
            return torch.tanh(mean + log_std.exp() * eps)

    def eval_actions(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions ``(T, A)`` for one observation per task ``(T, obs_dim)``:
        what every evaluation acts with (`act`, in torch, on the agent's device)."""
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.log_alpha.device)[:, None]
        return self.act(x, deterministic=True)[:, 0].cpu().numpy()

    def explore(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Exploration actions ``(T, A)`` for one observation per task ``(T, obs_dim)``.

        The draw of `act` with its noise from ``rng`` (which checkpoints save), on any device.
        On CPU the forward runs in NumPy where `NumpyActor` computes this actor.
        """
        obs = np.asarray(obs, dtype=np.float32)
        if self.numpy_actor.matches_torch():
            return self.numpy_actor.sample(obs, rng)
        return self._explore_in_torch(obs, rng)

    def _explore_in_torch(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """`explore` through `act` on the agent's device (the GPU path; tested on CPU)."""
        device = self.log_alpha.device
        noise = rng.standard_normal((obs.shape[0], 1, self.actor.action_dim), dtype=np.float32)
        x = torch.from_numpy(obs).to(device)[:, None]
        return self.act(x, noise=torch.from_numpy(noise).to(device))[:, 0].cpu().numpy()

    # ------------------------------------------------------------------ learning

    def update(self, batch: dict[str, Tensor], loss_scale: Tensor | None = None) -> dict[str, Tensor]:
        """One SAC step on a batch grouped by task (every tensor leads with T, B).

        ``loss_scale`` (T,) multiplies each task's critic loss before the ε test; it is the
        fault-injection hook for stability studies and is None in normal training.
        Returns detached per-task statistics (T,): the critic and actor losses, α, whether the
        loss was extreme, the policy's entropy estimate −log π and the critics' mean Q on the
        batch, and whether w was reset; none of them waits for the device.
        """
        with threads_for(batch["obs"], max(self.cfg.hidden)):
            return self._update(batch, loss_scale)

    def _update(self, batch: dict[str, Tensor], loss_scale: Tensor | None) -> dict[str, Tensor]:
        """The update, in the order the work happens: TD errors against the target critics;
        the losses, the ε test and the optimiser steps (`learn_together` or
        `learn_critic_then_actor`, per ``extreme_test``); log α's ceiling; Polyak averaging;
        the extreme-loss counts; the reset of extreme tasks' w.

        What is specific to PaCo: W (every task's w) is used by the actor and both critics,
        so its gradient comes from the critic loss and from the actor loss, and its
        optimiser steps once, on their sum, after both backward passes.
        """
        log_alpha = self._used_log_alpha()
        alpha = log_alpha.exp().detach()
        td = self.td_errors(batch, alpha, loss_scale)
        learn = (self.learn_together if self.cfg.extreme_test == "total"
                 else self.learn_critic_then_actor)
        extreme, actor_loss, entropy = learn(batch["obs"], alpha, log_alpha, td)
        self.clamp_log_alpha()
        self.soft_update()
        self.count_extremes(extreme)
        reset = (self.reset_extreme_tasks(extreme) if self.resets_extremes
                 else torch.zeros_like(extreme))
        return {
            "critic_loss": td.loss_per_task,
            "actor_loss": actor_loss,
            "alpha": alpha,
            "extreme": extreme,
            "entropy": entropy,
            "q_mean": td.q_mean,
            "w_reset": reset,
        }

    def _used_log_alpha(self) -> Tensor:
        """log α as the losses use it: floored at ``log_alpha_min``, as the official code's
        ``_get_log_alpha`` does, so that a log α below the floor gets no gradient."""
        floor = self.cfg.log_alpha_min
        return self.log_alpha if floor is None else self.log_alpha.clamp(min=floor)

    def td_errors(self, batch: dict[str, Tensor], alpha: Tensor,
                  loss_scale: Tensor | None) -> TDErrors:
        """Both critics' errors against r + γ (1 - done) (min of the target critics at a'
        - α log π(a'|s')), a' drawn from the current policy; scaled by √loss_scale."""
        w = self.composition
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample(batch["next_obs"], w)
            tq1, tq2 = self.critic_target(batch["next_obs"], next_action, w)
            target_v = torch.min(tq1, tq2) - alpha[:, None] * next_log_prob
            target_q = batch["reward"] + self.cfg.gamma * (1.0 - batch["done"]) * target_v
        q1, q2 = self.critic(batch["obs"], batch["action"], w)
        err1, err2 = q1 - target_q, q2 - target_q
        if loss_scale is not None:
            err1, err2 = err1 * loss_scale[:, None].sqrt(), err2 * loss_scale[:, None].sqrt()
        return TDErrors((err1, err2), (err1.pow(2) + err2.pow(2)).detach().mean(1),
                        (0.5 * (q1 + q2)).detach().mean(1))

    def _policy_sample(self, obs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """A reparameterised action, its log-probability and min(Q1, Q2) of it; the critic
        gets no gradient (the actor's loss needs only dQ/da) and sees W detached."""
        w = self.composition
        new_action, log_prob = self.actor.sample(obs, w)
        with _frozen(self.critic):
            pq1, pq2 = self.critic(obs, new_action, w.detach())
        return new_action, log_prob, torch.min(pq1, pq2)

    def learn_together(self, obs: Tensor, alpha: Tensor, log_alpha: Tensor,
                       td: TDErrors) -> tuple[Tensor, Tensor, Tensor]:
        """``extreme_test = total``, as the official code: every loss from the same networks,
        each task's critic, actor and α losses tested together against ε, every term of an
        extreme task masked, one backward pass. The actor loss has ALF's form: its gradient
        is that of -Q, its value 0.5 |dQ/da|² (+ α log π), which is what the test adds up.
        Returns the extreme tasks, the actor loss E[α log π - Q] and the entropy −log π."""
        new_action, log_prob, q = self._policy_sample(obs)
        (dq_da,) = torch.autograd.grad(q.sum(), new_action)
        to_target = (dq_da + new_action).detach() - new_action
        entropy_gap = log_prob.detach() + self.target_entropy
        actor_t = (0.5 * to_target.pow(2).sum(-1) + alpha[:, None] * log_prob).detach().mean(1)
        alpha_t = -(log_alpha.detach()[:, None] * entropy_gap).mean(1)
        extreme = self.is_extreme(CRITIC_SHARE * td.loss_per_task + actor_t + alpha_t)
        kept = self.keep(extreme, obs.shape[1])
        rest = (0.5 * kept.only(to_target).pow(2).sum()
                + (alpha[:, None] * kept.only(log_prob)).sum()
                - (log_alpha[:, None] * kept.only(entropy_gap)).sum()) / kept.samples

        optimizers = list(self.optimizers().values())
        _zero_grad(optimizers)
        self._critic_backward(td, kept)
        rest.backward()
        self._step_sitting_out(optimizers, extreme, extreme)
        return (extreme, (alpha[:, None] * log_prob - q).detach().mean(1),
                -log_prob.detach().mean(1))

    def learn_critic_then_actor(self, obs: Tensor, alpha: Tensor, log_alpha: Tensor,
                                td: TDErrors) -> tuple[Tensor, Tensor, Tensor]:
        """``extreme_test = split``: the critic loss is tested against ε and stepped first; the
        actor loss, from the stepped critic, is tested next (|loss| > ε), and masks the
        actor, α and the actor's share of W. Returns what `learn_together` returns."""
        extreme = self.is_extreme(td.loss_per_task)
        kept = self.keep(extreme, obs.shape[1])
        _zero_grad([self.composition_opt, self.critic_opt])
        self._critic_backward(td, kept)
        self.critic_opt.step()

        _, log_prob, q = self._policy_sample(obs)
        actor_terms = alpha[:, None] * log_prob - q
        actor_loss_t = actor_terms.detach().mean(1)
        critic_extreme, extreme = extreme, extreme | self.is_extreme(actor_loss_t.abs())
        kept = self.keep(extreme, obs.shape[1])
        actor_loss = kept.only(actor_terms).sum() / kept.samples
        entropy_gap = kept.only(log_prob.detach() + self.target_entropy)
        alpha_loss = -(log_alpha[:, None] * entropy_gap).sum() / kept.samples
        _zero_grad([self.actor_opt, self.alpha_opt])  # no actor_opt where extend freezes it
        (actor_loss + alpha_loss).backward()
        self._step_sitting_out([self.actor_opt, self.alpha_opt, self.composition_opt],
                               critic_extreme, extreme)
        return extreme, actor_loss_t, -log_prob.detach().mean(1)

    def _critic_backward(self, td: TDErrors, kept: Kept) -> None:
        """The gradient of the critic loss, Σ_i Σ kept err_i² / samples (times W's share,
        ``composition_critic_weight``; a rescale for the critics), one backward pass per
        critic, side by side where two CPUs are free (`paco.pair.in_pair`). Only W is in
        both; its two contributions add up to the same sum in either order."""
        weight = self.cfg.composition_critic_weight
        first, second = (weight * kept.only(err).pow(2).sum() / kept.samples for err in td.errors)
        in_pair(first.backward, second.backward, self.log_alpha.device)

    def _step_sitting_out(self, optimizers: list[torch.optim.Optimizer | None],
                          w_rows: Tensor, alpha_rows: Tensor) -> None:
        """Step the optimisers, then put back the W rows and temperatures of masked tasks.

        Where a task's own parameter got no gradient at all (its w when its losses were
        masked, its α when its actor loss was), Adam's momentum would still move it. Those
        rows are put back, so the task really sits the update out.
        """
        own = [(p, rows) for p, rows in ((self.composition, w_rows), (self.log_alpha, alpha_rows))
               if isinstance(p, nn.Parameter) and self.masks_extremes]
        before = [p.detach().clone() for p, _ in own]
        for opt in optimizers:
            if opt is not None:
                opt.step()
        with torch.no_grad():
            for (p, rows), old in zip(own, before, strict=True):
                p.copy_(torch.where(rows.view(-1, *[1] * (p.dim() - 1)), old, p))

    @torch.no_grad()
    def clamp_log_alpha(self) -> None:
        """Clamp log α to its ceiling in place, as the official ``max_log_alpha`` does."""
        if self.cfg.log_alpha_max is not None:
            self.log_alpha.clamp_(max=self.cfg.log_alpha_max)

    @torch.no_grad()
    def soft_update(self) -> None:
        """Polyak-average the critics into the target critics: θ' ← θ' + τ (θ - θ')."""
        torch._foreach_lerp_(list(self.critic_target.parameters()),
                             list(self.critic.parameters()), self.cfg.tau)

    @torch.no_grad()
    def count_extremes(self, extreme: Tensor) -> None:
        """Add this update's extreme tasks to their counts and consecutive streaks."""
        self.extreme_counts += extreme.long()
        self.extreme_streak.add_(1).mul_(extreme)
        torch.maximum(self.longest_extreme_streak, self.extreme_streak,
                      out=self.longest_extreme_streak)

    @torch.no_grad()
    def reset_extreme_tasks(self, extreme: Tensor) -> Tensor:
        """Set each extreme task's w to a random convex combination of the healthy tasks' w;
        return which tasks were reset (T,).

        The reset rows' Adam state restarts as well: no momentum, so old momentum does not
        carry them straight back, and the same mix of the healthy rows' second moments. (A zero
        second moment would not be bias-corrected back up, since the step count is shared,
        and would make the next steps several times the learning rate.) With no healthy task
        there is nothing to mix, and W is left alone. Written without host synchronisation,
        so it costs nothing when no task exploded.
        """
        healthy = (~extreme).to(self.composition.dtype)
        mix = torch.rand(self.num_tasks, self.num_tasks, device=extreme.device) * healthy
        mix = mix / mix.sum(dim=1, keepdim=True).clamp(min=1e-12)
        reset = (extreme & (healthy.sum() > 0))[:, None]
        w = self.composition
        w.copy_(torch.where(reset, mix @ w, w))
        state = self.composition_opt.state.get(w, {}) if self.composition_opt else {}  # W fixed
        if "exp_avg" in state:
            state["exp_avg"].masked_fill_(reset, 0.0)
            v = state["exp_avg_sq"]
            v.copy_(torch.where(reset, mix @ v, v))
        return reset[:, 0]


def _zero_grad(optimizers: list[torch.optim.Optimizer | None]) -> None:
    for opt in optimizers:
        if opt is not None:
            opt.zero_grad(set_to_none=True)
