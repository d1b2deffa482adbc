"""Multi-task SAC with compositional networks (PaCo) and its stabilisation scheme (A.2.4).

The actor and the twin critics are MLPs of compositional layers. One composition table
W (T × K) holds a row w_τ per task and is shared by all three networks; it has its own Adam
optimiser. Every tensor in an update is batched by task: observations are ``(T, B, 39)``.

Variants: ``paco`` masks tasks whose loss exceeds ε out of the update and resets their w to a
random convex combination of the healthy tasks' w; ``maskout`` only masks; ``vanilla`` does
neither; ``mtsac`` is the Multi-Task SAC baseline, one plain MLP with the task one-hot in its
input (W is then the fixed identity).
"""

from __future__ import annotations

import contextlib
import copy
import math
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from threadpoolctl import ThreadpoolController
from torch import Tensor, nn

from paco.config import AgentConfig
from paco.nn import CompositionalLinear, CompositionalMLP, GroupInit, OneHotMLP

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
"""The range into which the ``tanh`` std transform squashes the log-std."""
CLIPPED_LOG_STD_MIN, CLIPPED_LOG_STD_MAX = -10.0, 2.0
"""The official ``clipped_exp(clip_value_min=-10, clip_value_max=2)`` bounds of the log-std."""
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
SMALL_WORK = 1 << 25
"""Multiply-adds per layer (samples × widest layer²) up to which `MultiTaskSAC.act` and
`MultiTaskSAC.update` run their CPU ops on one thread: such ops are too small to gain from
more, and on a busy machine every parallel region can wait milliseconds for a core. The
`quick` preset (384 × 128²) falls under it; at 384 × 256² on an idle 2-core CPU, training
ran at 163 env steps/s on one thread against 101 on two."""


def build_network(cfg: AgentConfig, num_tasks: int, in_dim: int, out_dim: int,
                  role: str) -> nn.Module:
    """The ``actor`` or a ``critic`` network of the variant, initialised per ``cfg.init``."""
    if cfg.variant == "mtsac":
        net: nn.Module = OneHotMLP(in_dim, list(cfg.hidden), out_dim, num_tasks)
    else:
        net = CompositionalMLP(in_dim, list(cfg.hidden), out_dim, cfg.num_groups)
    if cfg.init == "official":
        official_init(net, role)
    return net


def linear_layers(net: nn.Module) -> list[nn.Module]:
    """The Linear (or compositional) layers of a `CompositionalMLP` or `OneHotMLP`, in order."""
    if isinstance(net, CompositionalMLP):
        return list(net.layers)
    return [m for m in net.net if isinstance(m, nn.Linear)]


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


def official_init(net: nn.Module, role: str) -> None:
    """Re-draw ``net`` (``actor`` or ``critic``) as the official code initialises it; each
    compositional layer still draws one group and copies it K times (A.2.1)."""
    hidden, output = OFFICIAL_WEIGHTS[role]
    layers = linear_layers(net)
    for i, layer in enumerate(layers):
        init = _zero_bias(output if i == len(layers) - 1 else hidden)
        if isinstance(layer, CompositionalLinear):
            layer.reset_parameters(init)
        else:
            with torch.no_grad():
                init(layer.weight.T, layer.bias)  # nn.Linear stores (out, in)


def actor_log_std(raw: Any, transform: str, tanh: Callable[[Any], Any]) -> Any:
    """The actor's log-std from its raw output, for the torch path (``torch.tanh``) and the
    NumPy one (``np.tanh``) alike: ``clipped_exp`` clamps it to [-10, 2], so that the std is
    the official exp(clamp(raw, -10, 2)); ``tanh`` maps it smoothly into [-5, 2]."""
    if transform == "clipped_exp":
        return raw.clip(CLIPPED_LOG_STD_MIN, CLIPPED_LOG_STD_MAX)
    return LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (tanh(raw) + 1)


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


class Actor(nn.Module):
    """A tanh-Gaussian policy; ``net(obs, w)`` gives the mean and the raw log-std of each
    action, which ``std_transform`` (see `actor_log_std`) turns into the log-std."""

    def __init__(self, net: nn.Module, action_dim: int, std_transform: str) -> None:
        super().__init__()
        self.net = net
        self.action_dim = action_dim
        self.std_transform = std_transform

    def forward(self, obs: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        mean, raw_log_std = self.net(obs, w).split(self.action_dim, dim=-1)
        return mean, actor_log_std(raw_log_std, self.std_transform, torch.tanh)

    def sample(self, obs: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        """A reparameterised action in [-1, 1] and its log-probability."""
        mean, log_std = self(obs, w)
        std = log_std.exp()
        u = mean + std * torch.randn_like(mean)
        action = torch.tanh(u)
        log_prob = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
        return action, log_prob

    def deterministic(self, obs: Tensor, w: Tensor) -> Tensor:
        return torch.tanh(self(obs, w)[0])


class TwinCritic(nn.Module):
    """Two Q-networks of the same shape; ``forward`` returns both, each ``(*lead, B)``."""

    def __init__(self, q1: nn.Module, q2: nn.Module) -> None:
        super().__init__()
        self.q1, self.q2 = q1, q2

    def forward(self, obs: Tensor, action: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        x = torch.cat([obs, action], dim=-1)
        return self.q1(x, w).squeeze(-1), self.q2(x, w).squeeze(-1)


def flush_subnormals() -> bool:
    """Make this thread's CPU arithmetic treat subnormal floats as zero (x86 FTZ and DAZ).

    As a run trains, Adam's moments of parameters with tiny or no gradients decay into the
    subnormal range (below 1.2e-38), and each operation on such a value costs tens to
    hundreds of cycles on x86: a trained quick-size agent's update ran 35 % slower than a
    fresh one's. Flushing them to zero changes results only in those last bits, and runs
    still repeat exactly from a seed. The flags belong to a thread: NumPy (`NumpyActor`) and
    MuJoCo, which run in the calling thread, flush too, and threads started later, such as
    torch's intra-op workers, inherit them. That is why this runs when `paco.agent` is first
    imported, before torch's worker threads exist. Returns whether torch's workers flush
    too (False where they were started before, by torch work done ahead of importing paco).
    """
    if not torch.set_flush_denormal(True):  # a CPU without FTZ/DAZ: nothing to do
        return True
    # 1.5e-39 from its bits (a float literal would already be flushed as it is converted),
    # on enough elements that torch splits the multiplication over its worker threads
    subnormal = torch.full((1 << 17,), 1 << 20, dtype=torch.int32).view(torch.float32)
    return not bool((subnormal * 1.0).any())


if not flush_subnormals():
    warnings.warn("torch's CPU worker threads were started before paco was imported, so they keep "
                  "slow subnormal arithmetic; import paco before running torch work", stacklevel=2)


@contextlib.contextmanager
def _one_thread() -> Iterator[None]:
    """torch's CPU ops on one thread inside the block."""
    threads = torch.get_num_threads()
    if threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def one_blas_thread() -> contextlib.AbstractContextManager[Any]:
    """The BLAS bundled with NumPy's wheel on one thread inside the block (torch's threads are
    left alone). The env loops around `NumpyActor` hold it: at paper size NumPy's OpenBLAS
    otherwise runs acting on a second, spinning thread that doubles its CPU time for no gain
    in wall time. A NumPy linked to a shared system BLAS is left as it is."""
    controller = ThreadpoolController()
    bundled = [lib.filepath for lib in controller.lib_controllers
               if "numpy" in Path(lib.filepath).parent.name]
    return controller.select(filepath=bundled).limit(limits=1)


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


class MultiTaskSAC(nn.Module):
    """The agent: networks, composition table W, per-task temperatures, and the update."""

    def __init__(self, cfg: AgentConfig, num_tasks: int, obs_dim: int, action_dim: int) -> None:
        super().__init__()
        flush_subnormals()  # also in a thread other than the one that imported paco
        self.cfg = cfg
        self.num_tasks = num_tasks
        self.target_entropy = target_entropy_of(cfg.target_entropy, action_dim)
        net = build_network
        self.actor = Actor(net(cfg, num_tasks, obs_dim, 2 * action_dim, "actor"), action_dim,
                           cfg.std_transform)
        critic_in = obs_dim + action_dim
        self.critic = TwinCritic(net(cfg, num_tasks, critic_in, 1, "critic"),
                                 net(cfg, num_tasks, critic_in, 1, "critic"))
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        if cfg.variant == "mtsac":
            self.register_buffer("composition", torch.eye(num_tasks))
        else:
            self.composition = nn.Parameter(
                initial_composition(num_tasks, cfg.num_groups, cfg.composition_init))
        self.log_alpha = nn.Parameter(torch.full((num_tasks,), math.log(cfg.init_alpha)))
        self.register_buffer("extreme_counts", torch.zeros(num_tasks, dtype=torch.long))
        # Consecutive extreme updates per task, and the longest run since it was last read:
        # a task masked on every update learns nothing, and the trainers report it.
        zeros = torch.zeros(num_tasks, dtype=torch.long)
        self.register_buffer("extreme_streak", zeros, persistent=False)
        self.register_buffer("longest_extreme_streak", zeros.clone(), persistent=False)
        self.make_optimizers()
        self.numpy_actor = NumpyActor(self)

    @property
    def masks_extremes(self) -> bool:
        return self.cfg.variant in ("paco", "maskout")

    @property
    def resets_extremes(self) -> bool:
        return self.cfg.variant == "paco"

    def is_extreme(self, loss_per_task: Tensor) -> Tensor:
        """The extreme-loss test (A.2.4), per task: the loss passes ε, or is not finite.

        With ε = ∞ (``paco extend``'s one-task stages) only NaN and infinite losses are.
        """
        return ~torch.isfinite(loss_per_task) | (loss_per_task > self.cfg.extreme_loss_threshold)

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

    @torch.inference_mode()
    def act(self, obs: Tensor, deterministic: bool = False, noise: Tensor | None = None) -> Tensor:
        """Actions ``(T, B, A)`` for observations ``(T, B, obs_dim)``, one row per task.

        The same draw as ``actor.sample`` (or ``actor.deterministic``), without its log-prob;
        ``noise`` (the standard normal draw, shaped like the actions) defaults to torch's.
        """
        with self._threads_for(obs):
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
        On CPU the forward runs in NumPy (see `NumpyActor`).
        """
        obs = np.asarray(obs, dtype=np.float32)
        if self.log_alpha.device.type == "cpu":
            return self.numpy_actor.sample(obs, rng)
        return self._explore_in_torch(obs, rng)

    def _explore_in_torch(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """`explore` through `act` on the agent's device (the GPU path; tested on CPU)."""
        device = self.log_alpha.device
        noise = rng.standard_normal((obs.shape[0], 1, self.actor.action_dim), dtype=np.float32)
        x = torch.from_numpy(obs).to(device)[:, None]
        return self.act(x, noise=torch.from_numpy(noise).to(device))[:, 0].cpu().numpy()

    def _threads_for(self, obs: Tensor) -> contextlib.AbstractContextManager[None]:
        """One CPU thread for work up to `SMALL_WORK` per layer, else torch's setting."""
        samples = obs.numel() // obs.shape[-1]
        small = samples * max(self.cfg.hidden) ** 2 <= SMALL_WORK
        return _one_thread() if small and obs.device.type == "cpu" else contextlib.nullcontext()

    def update(self, batch: dict[str, Tensor], loss_scale: Tensor | None = None) -> dict[str, Tensor]:
        """One SAC step on a batch grouped by task (every tensor leads with T, B).

        ``loss_scale`` (T,) multiplies each task's critic loss before the ε test; it is the
        fault-injection hook for stability studies and is None in normal training.
        Returns detached per-task statistics (T,): the critic and actor losses, α, whether the
        loss was extreme, the policy's entropy estimate −log π and the critics' mean Q on the
        batch, and whether w was reset; none of them waits for the device.
        """
        with self._threads_for(batch["obs"]):
            return self._update(batch, loss_scale)

    def _update(self, batch: dict[str, Tensor], loss_scale: Tensor | None) -> dict[str, Tensor]:
        w = self.composition
        obs, action, reward = batch["obs"], batch["action"], batch["reward"]
        next_obs, done = batch["next_obs"], batch["done"]
        log_alpha = self._used_log_alpha()
        alpha = log_alpha.exp().detach()

        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample(next_obs, w)
            tq1, tq2 = self.critic_target(next_obs, next_action, w)
            target_v = torch.min(tq1, tq2) - alpha[:, None] * next_log_prob
            target_q = reward + self.cfg.gamma * (1.0 - done) * target_v

        q1, q2 = self.critic(obs, action, w)
        err1, err2 = q1 - target_q, q2 - target_q
        if loss_scale is not None:
            err1, err2 = err1 * loss_scale[:, None].sqrt(), err2 * loss_scale[:, None].sqrt()
        critic_loss_t = (err1.pow(2) + err2.pow(2)).detach().mean(1)
        step = self._step_total if self.cfg.extreme_test == "total" else self._step_split
        extreme, actor_loss_t, entropy_t = step(obs, w, alpha, log_alpha, (err1, err2),
                                                critic_loss_t)

        with torch.no_grad():
            if self.cfg.log_alpha_max is not None:  # the official max_log_alpha
                self.log_alpha.clamp_(max=self.cfg.log_alpha_max)
            src = [p for p in self.critic.parameters()]
            dst = [p for p in self.critic_target.parameters()]
            torch._foreach_lerp_(dst, src, self.cfg.tau)
            self.extreme_counts += extreme.long()
            self.extreme_streak.add_(1).mul_(extreme)
            torch.maximum(self.longest_extreme_streak, self.extreme_streak,
                           out=self.longest_extreme_streak)
        reset = (self.reset_extreme_tasks(extreme) if self.resets_extremes
                 else torch.zeros_like(extreme))
        return {
            "critic_loss": critic_loss_t,
            "actor_loss": actor_loss_t,
            "alpha": alpha,
            "extreme": extreme,
            "entropy": entropy_t,
            "q_mean": (0.5 * (q1 + q2)).detach().mean(1),
            "w_reset": reset,
        }

    def _used_log_alpha(self) -> Tensor:
        """log α as the losses use it: floored at ``log_alpha_min``, as the official code's
        ``_get_log_alpha`` does, so that a log α below the floor gets no gradient."""
        floor = self.cfg.log_alpha_min
        return self.log_alpha if floor is None else self.log_alpha.clamp(min=floor)

    def _keep(self, extreme: Tensor) -> Tensor:
        """The tasks whose losses count: all but the extreme ones, where the variant masks."""
        return ~extreme if self.masks_extremes else torch.ones_like(extreme)

    def _policy_sample(self, obs: Tensor, w: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """A reparameterised action, its log-probability and min(Q1, Q2) of it; the critic
        gets no gradient (the actor's loss needs only dQ/da) and sees W detached."""
        new_action, log_prob = self.actor.sample(obs, w)
        with _frozen(self.critic):
            pq1, pq2 = self.critic(obs, new_action, w.detach())
        return new_action, log_prob, torch.min(pq1, pq2)

    def _step_split(self, obs: Tensor, w: Tensor, alpha: Tensor, log_alpha: Tensor,
                    errors: tuple[Tensor, Tensor],
                    critic_loss_t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``extreme_test = split``: the critic loss is tested against ε and stepped first; the
        actor loss, from the stepped critic, is tested next (|loss| > ε), and masks the
        actor, α and the actor's share of W. Returns the extreme tasks, the actor loss and
        the entropy estimate −log π of the policy's sample (the actor is not stepped yet)."""
        batch_size = obs.shape[1]
        extreme = self.is_extreme(critic_loss_t)
        keep = self._keep(extreme)
        n_keep = keep.sum().clamp(min=1) * batch_size
        # Masking the per-sample errors (not the task losses) keeps an exploded task's
        # inf/NaN out of the backward pass: its gradient is exactly zero.
        k = keep[:, None]
        critic_loss = sum(torch.where(k, err, 0).pow(2).sum() for err in errors) / n_keep

        if self.composition_opt is not None:
            self.composition_opt.zero_grad(set_to_none=True)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        _, log_prob, q = self._policy_sample(obs, w)
        actor_terms = alpha[:, None] * log_prob - q
        actor_loss_t = actor_terms.detach().mean(1)
        critic_extreme, extreme = extreme, extreme | self.is_extreme(actor_loss_t.abs())
        keep_actor = self._keep(extreme)[:, None]
        n_keep_actor = keep_actor.sum().clamp(min=1) * batch_size
        actor_loss = torch.where(keep_actor, actor_terms, 0).sum() / n_keep_actor
        entropy_gap = torch.where(keep_actor, log_prob.detach() + self.target_entropy, 0)
        alpha_loss = -(log_alpha[:, None] * entropy_gap).sum() / n_keep_actor

        if self.actor_opt is not None:  # None when paco extend freezes the whole actor
            self.actor_opt.zero_grad(set_to_none=True)
        self.alpha_opt.zero_grad(set_to_none=True)
        (actor_loss + alpha_loss).backward()
        self._step_sitting_out([self.actor_opt, self.alpha_opt, self.composition_opt],
                               critic_extreme, extreme)
        return extreme, actor_loss_t, -log_prob.detach().mean(1)

    def _step_total(self, obs: Tensor, w: Tensor, alpha: Tensor, log_alpha: Tensor,
                    errors: tuple[Tensor, Tensor],
                    critic_loss_t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``extreme_test = total``, as the official code: every loss from the same networks,
        each task's critic, actor and α losses tested together against ε, every term of an
        extreme task masked, one backward pass. The actor loss has ALF's form: its gradient
        is that of -Q, its value 0.5 |dQ/da|² (+ α log π), which is what the test adds up.
        Returns the extreme tasks, the actor loss and the entropy as `_step_split` reports
        them."""
        batch_size = obs.shape[1]
        new_action, log_prob, q = self._policy_sample(obs, w)
        (dq_da,) = torch.autograd.grad(q.sum(), new_action)
        to_target = (dq_da + new_action).detach() - new_action
        entropy_gap = log_prob.detach() + self.target_entropy
        actor_t = (0.5 * to_target.pow(2).sum(-1) + alpha[:, None] * log_prob).detach().mean(1)
        alpha_t = -(log_alpha.detach()[:, None] * entropy_gap).mean(1)
        extreme = self.is_extreme(CRITIC_SHARE * critic_loss_t + actor_t + alpha_t)
        k = self._keep(extreme)[:, None]
        n_keep = k.sum().clamp(min=1) * batch_size
        # Each term is masked before its square or product, as in `_step_split`.
        loss = (sum(torch.where(k, err, 0).pow(2).sum() for err in errors)
                + 0.5 * torch.where(k[..., None], to_target, 0).pow(2).sum()
                + (alpha[:, None] * torch.where(k, log_prob, 0)).sum()
                - (log_alpha[:, None] * torch.where(k, entropy_gap, 0)).sum()) / n_keep

        optimizers = list(self.optimizers().values())
        for opt in optimizers:
            opt.zero_grad(set_to_none=True)
        loss.backward()
        self._step_sitting_out(optimizers, extreme, extreme)
        return (extreme, (alpha[:, None] * log_prob - q).detach().mean(1),
                -log_prob.detach().mean(1))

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
        state = self.composition_opt.state.get(w, {})
        if "exp_avg" in state:
            state["exp_avg"].masked_fill_(reset, 0.0)
            v = state["exp_avg_sq"]
            v.copy_(torch.where(reset, mix @ v, v))
        return reset[:, 0]


class NumpyActor:
    """The actor's forward for one sample per task in NumPy, on zero-copy views of the agent.

    The trainer acts on T samples per env step. In torch that forward is mostly per-op
    dispatch, and the dispatch also evicts MuJoCo's working set from the core's caches: on
    the quick preset a torch act took 0.14 ms and made the env step after it 0.3 ms slower;
    this takes 0.04 ms and the step barely slows (``paco bench --case collect``). It computes what
    `CompositionalMLP` (one-sample path) or `OneHotMLP` and `Actor` compute. The views share
    memory with the parameters, so in-place optimiser steps show at once; they are rebuilt
    when a parameter tensor is replaced (as growing Φ does) or moved.
    """

    def __init__(self, agent: MultiTaskSAC) -> None:
        self.agent = agent
        self._key: list[tuple[int, torch.Size]] = []
        self._views: list[np.ndarray] = []

    def views(self) -> list[np.ndarray]:
        """W (or the one-hot table), then the actor network's parameters in module order."""
        tensors = [self.agent.composition]
        for layer in linear_layers(self.agent.actor.net):
            tensors += (layer.weight, layer.bias)
        key = [(t.data_ptr(), t.shape) for t in tensors]
        if key != self._key:
            self._views = [t.detach().numpy() for t in tensors]
            self._key = key
        return self._views

    def mean_and_log_std(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The Gaussian's mean and log-std ``(T, A)`` for float32 observations ``(T, obs)``."""
        w, *params = self.views()
        layers = list(zip(params[0::2], params[1::2], strict=True))
        compositional = isinstance(self.agent.actor.net, CompositionalMLP)
        x = obs if compositional else np.concatenate([obs, w], axis=1)
        for i, (weight, bias) in enumerate(layers):
            if compositional:  # x V_k + b_k for every group k, mixed with the task's w
                x = np.einsum("tk,kto->to", w, np.matmul(x, weight) + bias[:, None])
            else:  # nn.Linear stores (out, in)
                x = x @ weight.T + bias
            if i < len(layers) - 1:
                np.maximum(x, 0, out=x)
        actor = self.agent.actor
        a = actor.action_dim
        return x[:, :a], actor_log_std(x[:, a:], actor.std_transform, np.tanh)

    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """tanh(mean + std · ε), ε ~ N(0, 1) from ``rng``: `Actor.sample`'s action."""
        mean, log_std = self.mean_and_log_std(obs)
        noise = rng.standard_normal(mean.shape, dtype=np.float32)
        return np.tanh(mean + np.exp(log_std) * noise)


class GraphedUpdate:
    """Opt-in: ``agent.update`` replayed from a captured CUDA graph, on static batch tensors.

    One replay launches the whole update (critics, actor, α, W, target, resets) at once,
    which is what a small-batch update on a GPU needs; the update has no host sync, so it
    can be captured. ``__call__(batch)`` copies the batch into the static tensors and
    replays; the returned statistics are static tensors too, overwritten by the next call.
    The Adam optimisers are made ``capturable`` (step counts on the GPU), and capturing runs
    ``warmup`` real updates on the example batch first. No ``loss_scale``. With
    ``capture=False`` (any device) the same copy-in path calls the eager update, which is how
    the wrapper is tested without a GPU.
    """

    def __init__(self, agent: MultiTaskSAC, example: dict[str, Tensor], capture: bool = True,
                 warmup: int = 3) -> None:
        self.agent = agent
        self.static = {k: v.clone() for k, v in example.items()}
        self.graph: torch.cuda.CUDAGraph | None = None
        if not capture:
            return
        for opt in agent.optimizers().values():
            for group in opt.param_groups:
                group["capturable"] = True
            for state in opt.state.values():
                if "step" in state:
                    state["step"] = state["step"].to(example["obs"].device, torch.float32)
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):
            for _ in range(warmup):
                agent.update(self.static)
        torch.cuda.current_stream().wait_stream(stream)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.out = agent.update(self.static)

    def __call__(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        for k, v in batch.items():
            self.static[k].copy_(v)
        if self.graph is None:
            return self.agent.update(self.static)
        self.graph.replay()
        return self.out
