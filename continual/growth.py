"""Growing Φ: new parameter groups in every compositional layer, with the old groups frozen.

A grown layer holds the old K groups followed by the new ones. The old tasks get zeros in
the new columns of W, so they compose the same weights. A new group is the matching layer
of a source network composed at some w: the new task's own critic (`continual.sac.NewTaskCritic`)
for the critic, and for the actor either a freshly drawn actor (``grow_init="fresh"``) or Φ
itself at the best subspace point w* (``grow_init="best"``: a new task whose w is one-hot on
the new group then starts out acting as θ = Φ w*, exactly on the batched path, which composes
with the same matmul, and to float rounding on the one-sample acting path, which sums the
groups one by one).

What growth freezes: everything the old tasks' policies depend on that is not a new group.
The old groups are part of a Parameter: a gradient hook zeroes their gradient, and the
optimiser is a fresh Adam. Adam whose gradient has always been zero has zero moments, and its
step is then exactly zero, so the old groups stay bit-identical. Every other parameter (a
learnable layer norm's, a plain Linear layer's) stops requiring grad: it gets no gradient and
no optimiser. The view's target critic, Polyak-averaged towards the critic, is given back the
old target's values of all of them (`with_old_groups`). Buffers cannot be frozen so (a forward
pass may update them, as batch norm's running statistics), so `paco extend` refuses a network
that holds any (`refuse_unfreezable`). The check, `old_groups_equal`, compares every parameter
and buffer of the old network, bit for bit.
"""

from __future__ import annotations

import copy
from functools import partial

import torch
from torch import Tensor, nn

from paco.errors import PacoError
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


def _group_names(module: nn.Module) -> set[str]:
    """The names of the compositional layers' parameters, which hold the groups."""
    return {f"{name}.{p}" for name, m in module.named_modules() if isinstance(m, CompositionalLinear)
            for p in ("weight", "bias")}


def freeze_old_groups(module: nn.Module, k: int) -> None:
    """Let only the new groups learn: zero the gradient of the first ``k`` groups of every
    compositional layer, and stop every other parameter requiring grad."""
    groups = _group_names(module)
    for name, p in module.named_parameters():
        if name in groups:
            p.register_hook(partial(_zero_first, k))
        else:
            p.requires_grad_(False)


def _old_state(module: nn.Module) -> dict[str, Tensor]:
    return dict(module.named_parameters()) | dict(module.named_buffers())


def _old_parts(old: nn.Module, grown: nn.Module) -> list[tuple[Tensor, Tensor]]:
    """Each tensor of ``old``'s state with the part of ``grown``'s that must equal it: the
    first groups of a compositional layer's parameter, all of any other parameter or buffer."""
    before, after, groups = _old_state(old), _old_state(grown), _group_names(old)
    if before.keys() != after.keys():
        raise ValueError(f"not a grown copy: its state is {sorted(after)}, not {sorted(before)}")
    return [(a, after[name][: a.shape[0]] if name in groups else after[name])
            for name, a in before.items()]


def old_groups_equal(old: nn.Module, grown: nn.Module) -> bool:
    """Whether ``grown`` holds ``old``'s whole state bit for bit: each compositional layer
    starts with ``old``'s groups, and every other parameter and buffer is ``old``'s."""
    return all(torch.equal(a, b) for a, b in _old_parts(old, grown))


@torch.no_grad()
def with_old_groups(old: nn.Module, grown: nn.Module) -> nn.Module:
    """A copy of ``grown`` with ``old``'s first groups and every other parameter and buffer of
    ``old`` (for the critic target, which Polyak averaging moved towards the critic)."""
    out = copy.deepcopy(grown)
    for a, b in _old_parts(old, out):
        b.copy_(a)
    return out


def refuse_unfreezable(what: str, **networks: nn.Module) -> None:
    """Refuse, in one line naming them, networks whose old tasks growth could not keep: ones
    holding buffers, which no gradient freezing protects (a forward pass may change them)."""
    if names := [f"{role}.{name}" for role, net in networks.items() for name, _ in net.named_buffers()]:
        raise PacoError(f"{what}: paco extend cannot freeze the buffers of its networks, which a "
                        f"forward pass may change, so it cannot keep the old tasks' policies: "
                        f"{', '.join(names)}")
