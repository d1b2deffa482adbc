"""The ``update`` case: one ``MultiTaskSAC.update`` of variant ``paco`` against variant
``mtsac`` of the same width, on the same batch (``--compile``, ``--cuda-graph`` apply to both).
``ratio`` = paco / mtsac.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from paco.agent import MultiTaskSAC
from paco.bench.common import cycling, make_agent, random_batch, size_config, task_count, timed
from paco.fastpath import GraphedUpdate


def compile_networks(agent: MultiTaskSAC) -> None:
    """torch.compile the agent's networks in place (their modules and names stay)."""
    for net in (agent.actor.net, agent.critic.q1, agent.critic.q2,
                agent.critic_target.q1, agent.critic_target.q2):
        net.compile()


def bench_update(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    cfg = size_config(args.size)
    t = task_count(cfg)
    per_task = max(1, cfg.agent.batch_size // t)
    batches = [random_batch(t, per_task, device, seed) for seed in range(4)]
    sides: dict[str, Callable[[], object]] = {}
    for variant in ("paco", "mtsac"):
        torch.manual_seed(0)
        agent = make_agent(cfg, variant, device)
        if args.compile:
            compile_networks(agent)
        update: Callable[[dict[str, Tensor]], object] = agent.update
        if args.cuda_graph:
            update = GraphedUpdate(agent.update, agent.optimizers().values(), batches[0])
        sides[variant] = cycling(update, batches)
    shape = {"tasks": t, "per_task_batch": per_task,
             "hidden": list(cfg.agent.hidden), "K": cfg.agent.num_groups}
    return timed(args, device, sides, {"ratio": ("paco", "mtsac")}, shape=shape,
                 cuda_graph=bool(args.cuda_graph))
