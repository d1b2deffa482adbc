"""Task-conditioned networks: compositional layers θ_τ = Φ w_τ (eq. 5), and the one-hot MLP.

A `CompositionalLinear` holds K weight groups V (K, in, out) and K bias groups b (K, out).
For a task with compositional vector w (K,), it acts as the Linear layer with weight
Σ_k w_k V_k and bias Σ_k w_k b_k. The weights are composed first (one small matmul of W with
Φ), then the batch goes through one batched matmul per task. The batch is never expanded
K-fold, so the layer costs about what a plain Linear layer costs. One sample per task
(acting) is the exception: composing would cost more than the sample, so each task's sample
goes through the K groups, one matrix-vector product per task and group, and the outputs are
mixed.

Every network here is a `TaskConditionedNetwork`, ``forward(x, w)``; `NETWORKS` declares each
one for ``agent.network`` (how to build it, whether W is learned, its layers, its NumPy
forward), and a new one plugs in there.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from paco.pair import in_pair

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
"""The range into which the ``tanh`` std transform squashes the log-std."""
CLIPPED_LOG_STD_MIN, CLIPPED_LOG_STD_MAX = -10.0, 2.0
"""The official ``clipped_exp(clip_value_min=-10, clip_value_max=2)`` bounds of the log-std."""

GroupInit = Callable[[Tensor, Tensor], None]
"""Fills one parameter group in place: its weight ``(in, out)`` and its bias ``(out,)``."""


def linear_default_init(weight: Tensor, bias: Tensor) -> None:
    """What nn.Linear draws: weight and bias uniform in ±1/√fan_in."""
    bound = 1.0 / math.sqrt(weight.shape[0])
    weight.uniform_(-bound, bound)
    bias.uniform_(-bound, bound)


def _ordered_sum(w: Tensor, groups: Tensor) -> Tensor:
    """Σ_k w[:, k] · groups[k], added in group order, for w ``(L, K)`` and groups ``(K, ...)``.

    Each step is one in-place multiply-add, so a group with weight 0 adds exactly nothing.
    """
    out = w[:, :1] * groups[0]
    for k in range(1, w.shape[1]):
        out.addcmul_(w[:, k : k + 1], groups[k])
    return out


class CompositionalLinear(nn.Module):
    """A Linear layer whose weight and bias are a w-weighted sum of K parameter groups.

    ``forward(x, w)`` takes x of shape ``(*lead, B, in)`` and w of shape ``(*lead, K)`` and
    returns ``(*lead, B, out)``. One task: x ``(B, in)``, w ``(K,)``. A batch grouped by
    task: x ``(T, B, in)``, w ``(T, K)``.
    """

    def __init__(self, in_features: int, out_features: int, num_groups: int) -> None:
        super().__init__()
        if min(in_features, out_features, num_groups) < 1:
            raise ValueError(
                f"in_features, out_features and num_groups must be >= 1, got "
                f"{in_features}, {out_features}, {num_groups}"
            )
        self.in_features = in_features
        self.out_features = out_features
        self.weight = nn.Parameter(torch.empty(num_groups, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(num_groups, out_features))
        self.reset_parameters()

    @property
    def num_groups(self) -> int:
        return self.weight.shape[0]

    def reset_parameters(self, init: GroupInit = linear_default_init) -> None:
        """Identical initialisation (A.2.1): draw one group with ``init`` (by default as
        nn.Linear would), copy it K times."""
        with torch.no_grad():
            first_w = torch.empty(self.in_features, self.out_features)
            first_b = torch.empty(self.out_features)
            init(first_w, first_b)
            self.weight.copy_(first_w.expand_as(self.weight))
            self.bias.copy_(first_b.expand_as(self.bias))

    def compose(self, w: Tensor) -> tuple[Tensor, Tensor]:
        """Per-task weight ``(L, in, out)`` and bias ``(L, out)`` for w of shape ``(L, K)``.

        Training composes with one matmul. Acting (inference mode) adds the groups one by one
        in group order instead, so that groups appended with zero weight by ``paco extend``
        leave every old task's actions bit-identical; a matmul may sum in another order.
        """
        flat = self.weight.flatten(1)
        if torch.is_inference_mode_enabled():
            weight, bias = _ordered_sum(w, flat), _ordered_sum(w, self.bias)
        else:
            weight, bias = w @ flat, w @ self.bias
        return weight.view(-1, self.in_features, self.out_features), bias

    def forward(self, x: Tensor, w: Tensor) -> Tensor:
        k = self.num_groups
        if w.shape[-1] != k:
            raise ValueError(f"w must end in K={k}, got shape {tuple(w.shape)}")
        if x.dim() != w.dim() + 1 or x.shape[:-2] != w.shape[:-1]:
            raise ValueError(
                f"x must be (*lead, B, {self.in_features}) for w of shape (*lead, {k}); "
                f"got x {tuple(x.shape)} and w {tuple(w.shape)}"
            )
        if x.shape[-1] != self.in_features:
            raise ValueError(f"x must end in in_features={self.in_features}, got {x.shape[-1]}")
        lead, batch = w.shape[:-1], x.shape[-2]
        flat_w = w.reshape(-1, k)
        if batch == 1:
            # One sample per task (acting): run it through every group, x V_k + b_k, and mix
            # the K outputs in group order. That writes no weight per task, and, like the
            # ordered compose, a group with weight 0 changes no bit. Each task is its own
            # one-row product (V_k is a stride-0 view, not a copy): a BLAS picks its kernel
            # by the row count, so stacking the tasks as rows of one matmul would let the
            # number of tasks change an old task's actions (on AMD EPYC: 1-3 rows vs 4+).
            rows = x.reshape(-1, 1, self.in_features)
            tasks, out = rows.shape[0], self.out_features
            per_group = torch.stack([
                torch.baddbmm(self.bias[g].expand(tasks, 1, out), rows,
                              self.weight[g].expand(tasks, -1, -1))
                for g in range(k)
            ])
            return _ordered_sum(flat_w, per_group.view(k, tasks, out)).view(*lead, 1, out)
        weight, bias = self.compose(flat_w)
        flat_x = x.reshape(weight.shape[0], batch, self.in_features)
        y = torch.baddbmm(bias.unsqueeze(1), flat_x, weight)
        return y.view(*lead, batch, self.out_features)

    def extra_repr(self) -> str:
        return f"in={self.in_features}, out={self.out_features}, K={self.num_groups}"


class CompositionalMLP(nn.Module):
    """An MLP of `CompositionalLinear` layers with ReLU between them, output layer included."""

    def __init__(self, in_features: int, hidden: list[int], out_features: int, num_groups: int):
        super().__init__()
        sizes = [in_features, *hidden, out_features]
        self.layers = nn.ModuleList(
            CompositionalLinear(a, b, num_groups) for a, b in zip(sizes[:-1], sizes[1:], strict=True)
        )

    def forward(self, x: Tensor, w: Tensor) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x, w)
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return x


class OneHotMLP(nn.Module):
    """The Multi-Task SAC network: one shared plain MLP with the task's one-hot w in its input.

    It takes the same ``(x, w)`` arguments as `CompositionalMLP`; with W fixed to the identity,
    each task's w is its one-hot code.
    """

    def __init__(self, in_features: int, hidden: list[int], out_features: int, num_tasks: int):
        super().__init__()
        sizes = [in_features + num_tasks, *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(sizes[:-1], sizes[1:], strict=True):
            layers += [nn.Linear(a, b), nn.ReLU()]
        layers.append(nn.Linear(sizes[-1], out_features))
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor, w: Tensor) -> Tensor:
        code = w.unsqueeze(-2).expand(*x.shape[:-1], w.shape[-1])
        return self.net(torch.cat([x, code], dim=-1))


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
    """Two Q-networks of the same shape; ``forward`` returns both, each ``(*lead, B)``, computed
    side by side on two threads where two CPUs are free (`paco.pair.in_pair`)."""

    def __init__(self, q1: nn.Module, q2: nn.Module) -> None:
        super().__init__()
        self.q1, self.q2 = q1, q2

    def forward(self, obs: Tensor, action: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        x = torch.cat([obs, action], dim=-1)
        return in_pair(lambda: self.q1(x, w).squeeze(-1), lambda: self.q2(x, w).squeeze(-1),
                       x.device)


class TaskConditionedNetwork(Protocol):
    """What the actor and the critics need of a network: ``forward(x, w)`` maps inputs
    ``(*lead, B, in)`` and task vectors ``(*lead, W)`` to ``(*lead, B, out)``; W's width is
    K for a compositional network, T for the one-hot one."""

    def __call__(self, x: Tensor, w: Tensor) -> Tensor: ...


NumpyForward = Callable[[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]]], np.ndarray]
"""A network's one-sample forward in NumPy: ``(x (T, in), w (T, W), [(weight, bias), ...])``
to ``(T, out)``, on the layers as `NetworkSpec.layers` lists them."""


@dataclass(frozen=True)
class NetworkSpec:
    """Everything paco needs to know about one kind of network (one entry of `NETWORKS`)."""

    build: Callable[[int, list[int], int, int], nn.Module]
    """``build(in, hidden, out, width of w)``; the result is a `TaskConditionedNetwork`."""
    learned_w: bool
    """True: W is a learned (T, K) table and w has width K = ``agent.num_groups`` (it can grow,
    and ``paco extend`` and the W figures apply); False: W is the fixed (T, T) identity."""
    layers: Callable[[nn.Module], list[nn.Module]]
    """The network's Linear or `CompositionalLinear` layers, input to output (initialisation,
    the NumPy actor, analysis)."""
    numpy_forward: NumpyForward | None = None
    """Its forward in NumPy for acting on CPU (`paco.fastpath.NumpyActor`), or None to act in
    torch."""


def _compositional_numpy(x: np.ndarray, w: np.ndarray,
                         layers: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    for i, (weight, bias) in enumerate(layers):  # x V_k + b_k per group k, mixed with w
        x = np.einsum("tk,kto->to", w, np.matmul(x, weight) + bias[:, None])
        if i < len(layers) - 1:
            np.maximum(x, 0, out=x)
    return x


def _onehot_numpy(x: np.ndarray, w: np.ndarray,
                  layers: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    x = np.concatenate([x, w], axis=1)
    for i, (weight, bias) in enumerate(layers):
        x = x @ weight.T + bias  # nn.Linear stores (out, in)
        if i < len(layers) - 1:
            np.maximum(x, 0, out=x)
    return x


NETWORKS: dict[str, NetworkSpec] = {
    "compositional": NetworkSpec(CompositionalMLP, learned_w=True,
                                 layers=lambda net: list(net.layers),
                                 numpy_forward=_compositional_numpy),
    "onehot": NetworkSpec(OneHotMLP, learned_w=False,
                          layers=lambda net: [m for m in net.net if isinstance(m, nn.Linear)],
                          numpy_forward=_onehot_numpy),
}
"""``agent.network`` -> its `NetworkSpec`. This table is the one place a network is declared:
configs, the agent, the trainers, the loader and the fast path read it. A new network is
one more entry (see the manual's docs/adding-a-network.md)."""


def actor_log_std(raw: Any, transform: str, tanh: Callable[[Any], Any]) -> Any:
    """The actor's log-std from its raw output, for the torch path (``torch.tanh``) and the
    NumPy one (``np.tanh``) alike: ``clipped_exp`` clamps it to [-10, 2], so that the std is
    the official exp(clamp(raw, -10, 2)); ``tanh`` maps it smoothly into [-5, 2]."""
    if transform == "clipped_exp":
        return raw.clip(CLIPPED_LOG_STD_MIN, CLIPPED_LOG_STD_MAX)
    return LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (tanh(raw) + 1)
