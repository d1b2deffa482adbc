"""Growing Φ: new parameter groups in every compositional layer, with the old groups frozen.

A grown layer holds the old K groups followed by the new ones. The old tasks get zeros in
the new columns of W, so they compose the same weights. A new group is the matching layer
of a source network composed at some w: the new task's own critic (`continual.sac.NewTaskCritic`)
for the critic, and for the actor either a freshly drawn actor (``--grow-init fresh``) or Φ
itself at the best subspace point w* (``--grow-init best``: a new task whose w is one-hot on
the new group then starts out acting as θ = Φ w*, exactly on the batched path, which composes
with the same matmul, and to float rounding on the one-sample acting path, which sums the
groups one by one).

Freezing part of a Parameter: a gradient hook zeroes the old groups' gradient, and the
optimiser is a fresh Adam. Adam whose gradient has always been zero has zero moments, and its
step is then exactly zero, so the old groups stay bit-identical.
"""

from __future__ import annotations

import copy
from functools import partial

import torch
from torch import Tensor, nn

from paco.nn import CompositionalLinear


def comp_layers(module: nn.Module) -> list[CompositionalLinear]:
    """The compositional layers of a module, in order."""
    return [m for m in module.modules() if isinstance(m, CompositionalLinear)]


@torch.no_grad()
def grow(module: nn.Module, w: Tensor, groups: int, source: nn.Module | None = None) -> nn.Module:
    """A trainable copy of ``module`` with ``groups`` new groups per layer.

    Each new group is the matching layer of ``source`` (default: ``module``) composed at w,
    Σ_k w_k V_k, so a critic can keep the old groups of the shared critic while its new groups
    come from the new task's own critic (``source`` with one group, w = [1]).
    """
    grown = copy.deepcopy(module)
    sources = comp_layers(module if source is None else source)
    for layer, src in zip(comp_layers(grown), sources, strict=True):
        weight, bias = src.compose(w[None])
        layer.weight = nn.Parameter(torch.cat([layer.weight, weight.expand(groups, -1, -1)]))
        layer.bias = nn.Parameter(torch.cat([layer.bias, bias.expand(groups, -1)]))
    grown.requires_grad_(True)
    return grown


def _zero_first(k: int, grad: Tensor) -> Tensor:
    return torch.cat([torch.zeros_like(grad[:k]), grad[k:]])


def freeze_old_groups(module: nn.Module, k: int) -> None:
    """Zero the gradient of the first ``k`` groups of every layer, so only new groups learn."""
    for layer in comp_layers(module):
        for p in (layer.weight, layer.bias):
            p.register_hook(partial(_zero_first, k))


def old_groups_equal(old: nn.Module, grown: nn.Module) -> bool:
    """Whether every layer of ``grown`` starts with ``old``'s groups, bit for bit."""
    pairs = zip(comp_layers(old), comp_layers(grown), strict=True)
    return all(
        torch.equal(a.weight, b.weight[: a.num_groups]) and torch.equal(a.bias, b.bias[: a.num_groups])
        for a, b in pairs
    )


@torch.no_grad()
def with_old_groups(old: nn.Module, grown: nn.Module) -> nn.Module:
    """A copy of ``grown`` whose first groups are ``old``'s (for the critic target)."""
    out = copy.deepcopy(grown)
    for a, b in zip(comp_layers(old), comp_layers(out), strict=True):
        b.weight[: a.num_groups] = a.weight
        b.bias[: a.num_groups] = a.bias
    return out
