"""The ``layer`` case: forward + backward of the critic-shaped compositional MLP in its grouped
form, against a plain ``nn.Linear`` MLP of the same widths on the same total batch, and against
the per-sample form of the official code (every sample expanded K-fold through the K groups,
outputs mixed with w). ``ratio`` = grouped / plain, ``ratio_per_sample`` = per-sample /
grouped.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from paco.bench.common import size_config, task_count, timed
from paco.envs import ACTION_DIM, OBS_DIM
from paco.nn import CompositionalMLP


def per_sample_forward(mlp: CompositionalMLP, x: Tensor, w: Tensor) -> Tensor:
    """The official code's form of a compositional MLP: each sample expanded K-fold.

    x is ``(N, in)`` and w ``(N, K)``, one compositional vector per sample. Each layer runs
    every sample through all K parameter groups and mixes the K outputs with the sample's w,
    so a layer costs K times a plain one. It is the benchmark's baseline, not used in training.
    """
    mix = w.t().unsqueeze(-1)  # (K, N, 1)
    for i, layer in enumerate(mlp.layers):
        k = layer.num_groups
        h = torch.baddbmm(layer.bias.unsqueeze(1), x.expand(k, *x.shape), layer.weight)
        x = (h * mix).sum(0)
        if i < len(mlp.layers) - 1:
            x = torch.relu(x)
    return x


def plain_mlp(sizes: list[int]) -> nn.Sequential:
    """``nn.Linear`` layers of these widths with ReLU between them."""
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


def bench_layer(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    cfg = size_config(args.size)
    tasks, k, hidden = task_count(cfg), cfg.agent.num_groups, list(cfg.agent.hidden)
    per_task = max(1, cfg.agent.batch_size // tasks)
    sizes = [OBS_DIM + ACTION_DIM, *hidden, 1]
    torch.manual_seed(0)
    grouped = CompositionalMLP(sizes[0], hidden, 1, k).to(device)
    plain = plain_mlp(sizes).to(device)
    w = torch.randn(tasks, k, device=device, requires_grad=True)
    x = torch.randn(tasks, per_task, sizes[0], device=device)
    flat_x = x.reshape(tasks * per_task, sizes[0])
    task_of_sample = torch.arange(tasks, device=device).repeat_interleave(per_task)
    grouped_fn: Callable[..., Tensor] = grouped
    plain_fn: Callable[..., Tensor] = plain
    per_sample_fn: Callable[..., Tensor] = per_sample_forward
    if args.compile:
        grouped_fn, plain_fn = torch.compile(grouped), torch.compile(plain)
        per_sample_fn = torch.compile(per_sample_forward)

    def backward(y: Tensor, params: list[Tensor]) -> None:
        for p in params:
            p.grad = None
        y.square().mean().backward()

    grouped_params = [*grouped.parameters(), w]
    sides = {
        "grouped": lambda: backward(grouped_fn(x, w), grouped_params),
        "plain": lambda: backward(plain_fn(flat_x), list(plain.parameters())),
        "per_sample": lambda: backward(
            per_sample_fn(grouped, flat_x, w[task_of_sample]), grouped_params),
    }
    return timed(args, device, sides,
                 {"ratio": ("grouped", "plain"), "ratio_per_sample": ("per_sample", "grouped")},
                 shape={"tasks": tasks, "per_task_batch": per_task, "widths": sizes, "K": k})
