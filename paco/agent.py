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
from paco.nn import CompositionalMLP, OneHotMLP

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
MASKED_STREAK_WARNING = 1000
"""Consecutive masked updates of a task after which `paco train` and `paco extend` warn that
it is not learning."""
SMALL_WORK = 1 << 25
"""Multiply-adds per layer (samples × widest layer²) up to which `MultiTaskSAC.act` and
`MultiTaskSAC.update` run their CPU ops on one thread: such ops are too small to gain from
more, and on a busy machine every parallel region can wait milliseconds for a core. The
`quick` preset (384 × 128²) falls under it; at 384 × 256² on an idle 2-core CPU, training
ran at 163 env steps/s on one thread against 101 on two."""


def build_network(cfg: AgentConfig, num_tasks: int, in_dim: int, out_dim: int) -> nn.Module:
    if cfg.variant == "mtsac":
        return OneHotMLP(in_dim, list(cfg.hidden), out_dim, num_tasks)
    return CompositionalMLP(in_dim, list(cfg.hidden), out_dim, cfg.num_groups)


def squash_log_std(raw: Any, tanh: Callable[[Any], Any]) -> Any:
    """The network's raw log-std output mapped smoothly into [LOG_STD_MIN, LOG_STD_MAX]
    (a torch tensor with ``torch.tanh``, an array with ``np.tanh``)."""
    return LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (tanh(raw) + 1)


class Actor(nn.Module):
    """A tanh-Gaussian policy; ``net(obs, w)`` gives the mean and log-std of each action."""

    def __init__(self, net: nn.Module, action_dim: int) -> None:
        super().__init__()
        self.net = net
        self.action_dim = action_dim

    def forward(self, obs: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        mean, raw_log_std = self.net(obs, w).split(self.action_dim, dim=-1)
        return mean, squash_log_std(raw_log_std, torch.tanh)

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
        self.target_entropy = -float(action_dim)
        net = build_network
        self.actor = Actor(net(cfg, num_tasks, obs_dim, 2 * action_dim), action_dim)
        self.critic = TwinCritic(
            net(cfg, num_tasks, obs_dim + action_dim, 1), net(cfg, num_tasks, obs_dim + action_dim, 1)
        )
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        if cfg.variant == "mtsac":
            self.register_buffer("composition", torch.eye(num_tasks))
        else:
            # Each row sums to 1: with the groups initialised identically (A.2.1), every
            # task then starts from the same θ = V, while the rows still differ so that the
            # groups receive different gradients and can specialise.
            noise = torch.randn(num_tasks, cfg.num_groups)
            self.composition = nn.Parameter(noise - noise.mean(1, keepdim=True) + 1 / cfg.num_groups)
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
        alpha = self.log_alpha.exp().detach()
        batch_size = obs.shape[1]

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
        extreme = self.is_extreme(critic_loss_t)
        keep = ~extreme if self.masks_extremes else torch.ones_like(extreme)
        n_keep = keep.sum().clamp(min=1) * batch_size
        # Masking the per-sample errors (not the task losses) keeps an exploded task's
        # inf/NaN out of the backward pass: its gradient is exactly zero.
        k = keep[:, None]
        critic_loss = (
            torch.where(k, err1, 0).pow(2).sum() + torch.where(k, err2, 0).pow(2).sum()
        ) / n_keep

        if self.composition_opt is not None:
            self.composition_opt.zero_grad(set_to_none=True)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        new_action, log_prob = self.actor.sample(obs, w)
        with _frozen(self.critic):  # the actor loss needs dQ/da, not the critic's gradients
            pq1, pq2 = self.critic(obs, new_action, w.detach())
        actor_terms = alpha[:, None] * log_prob - torch.min(pq1, pq2)
        actor_loss_t = actor_terms.detach().mean(1)
        actor_extreme = self.is_extreme(actor_loss_t.abs())
        critic_extreme, extreme = extreme, extreme | actor_extreme
        keep_actor = ~extreme if self.masks_extremes else torch.ones_like(extreme)
        n_keep_actor = keep_actor.sum().clamp(min=1) * batch_size
        actor_loss = torch.where(keep_actor[:, None], actor_terms, 0).sum() / n_keep_actor
        entropy_gap = torch.where(keep_actor[:, None], log_prob.detach() + self.target_entropy, 0)
        alpha_loss = -(self.log_alpha[:, None] * entropy_gap).sum() / n_keep_actor

        if self.actor_opt is not None:  # None when paco extend freezes the whole actor
            self.actor_opt.zero_grad(set_to_none=True)
        self.alpha_opt.zero_grad(set_to_none=True)
        (actor_loss + alpha_loss).backward()
        # Where a task's own parameter got no gradient at all (its w when its critic loss was
        # masked, and then its actor loss too; its α when either was), Adam's momentum would
        # still move it. Those rows are put back, so the task really sits the update out.
        own = [(p, rows) for p, rows in ((self.composition, critic_extreme),
                                         (self.log_alpha, extreme))
               if isinstance(p, nn.Parameter) and self.masks_extremes]
        before = [p.detach().clone() for p, _ in own]
        if self.actor_opt is not None:
            self.actor_opt.step()
        self.alpha_opt.step()
        if self.composition_opt is not None:
            self.composition_opt.step()
        with torch.no_grad():
            for (p, rows), old in zip(own, before, strict=True):
                p.copy_(torch.where(rows.view(-1, *[1] * (p.dim() - 1)), old, p))

        with torch.no_grad():
            src = [p for p in self.critic.parameters()]
            dst = [p for p in self.critic_target.parameters()]
            torch._foreach_lerp_(dst, src, self.cfg.tau)
            self.extreme_counts += extreme.long()
            self.extreme_streak.add_(1).mul_(extreme)
            torch.maximum(self.longest_extreme_streak, self.extreme_streak,
                           out=self.longest_extreme_streak)
        reset = self.reset_extreme_tasks(extreme) if self.resets_extremes else torch.zeros_like(extreme)
        return {
            "critic_loss": critic_loss_t,
            "actor_loss": actor_loss_t,
            "alpha": alpha,
            "extreme": extreme,
            "entropy": -log_prob.detach().mean(1),
            "q_mean": (0.5 * (q1 + q2)).detach().mean(1),
            "w_reset": reset,
        }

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
        net = self.agent.actor.net
        layers = net.layers if isinstance(net, CompositionalMLP) else [
            m for m in net.net if isinstance(m, nn.Linear)]
        tensors = [self.agent.composition]
        for layer in layers:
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
        a = self.agent.actor.action_dim
        return x[:, :a], squash_log_std(x[:, a:], np.tanh)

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
