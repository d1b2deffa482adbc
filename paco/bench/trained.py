"""The ``trained`` case: ``MultiTaskSAC.update`` of a trained agent (``--checkpoint``, or a fresh
one aged by `age_like_training`) against a fresh agent of the same shape, on one CPU thread.
``ratio`` = trained / fresh as paco runs them (subnormals flushed), ``ratio_no_flush`` the same
with subnormals kept.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import math
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import Tensor

from paco.agent import MultiTaskSAC
from paco.bases import load_checkpoint
from paco.bench.common import cycling, make_agent, random_batch, size_config, timed
from paco.checkpoint import agent_from_checkpoint
from paco.envs import ACTION_DIM, OBS_DIM
from paco.errors import PacoError
from paco.nn import CompositionalLinear

DEAD_UNIT_SHARE = 0.15
"""Share of hidden units `age_like_training` kills in each hidden layer."""


@contextlib.contextmanager
def subnormals_kept() -> Iterator[None]:
    """This thread's arithmetic keeps subnormal floats inside the block (paco flushes them
    everywhere else, see `paco.fastpath.flush_subnormals`)."""
    torch.set_flush_denormal(False)
    try:
        yield
    finally:
        torch.set_flush_denormal(True)


@subnormals_kept()
def subnormal_count(agent: MultiTaskSAC) -> tuple[int, int]:
    """(subnormal, all) float values among the agent's tensors and its Adam states."""
    tensors = list(agent.state_dict().values())
    for opt in agent.optimizers().values():
        tensors += [v for state in opt.state.values() for v in state.values()]
    floats = [t for t in tensors if isinstance(t, torch.Tensor) and t.is_floating_point()]
    tiny = torch.finfo(torch.float32).tiny
    subnormal = sum(int(((t != 0) & (t.abs() < tiny)).sum()) for t in floats)
    return subnormal, sum(t.numel() for t in floats)


@subnormals_kept()
def age_like_training(agent: MultiTaskSAC, batch: dict[str, Tensor], seed: int = 0) -> None:
    """Give a fresh agent the subnormal-rich state that a long run builds up, in its own way.

    In training, hidden ReLU units die (never active again): every weight and bias feeding
    them gets zero gradient from then on, and Adam multiplies their second moments by β2
    (0.999) every update, so after tens of thousands of updates those moments sit in the
    subnormal range, where they stay for about 16,000 more updates (their first moments
    passed through it, by β1, long before). This runs real updates, kills
    `DEAD_UNIT_SHARE` of each hidden layer's units (a very negative bias), runs one more
    update so that their gradients are zero, and then ages the moments that got no gradient
    as that many further updates would: v by β2^n into the subnormal range, m to zero.
    """
    for _ in range(3):
        agent.update(batch)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for net in (agent.actor.net, agent.critic.q1, agent.critic.q2):
            for layer in [m for m in net.modules() if isinstance(m, CompositionalLinear)][:-1]:
                dead = torch.rand(layer.out_features, generator=g) < DEAD_UNIT_SHARE
                layer.bias[:, dead] = -1e6
    agent.update(batch)
    tiny = torch.finfo(torch.float32).tiny
    with torch.no_grad():
        for opt in agent.optimizers().values():
            for p, state in opt.state.items():
                if "exp_avg_sq" not in state or p.grad is None:
                    continue
                v = state["exp_avg_sq"]
                idle = (p.grad == 0) & (v != 0)
                # as many updates of ×β2 as take each moment just below the smallest normal
                updates = torch.log(v.double() / tiny * 2).div(-math.log(0.999)).ceil().clamp(min=0)
                aged = v.double() * torch.full_like(updates, 0.999, dtype=torch.float64) ** updates
                v.copy_(torch.where(idle, aged.float(), v))
                state["exp_avg"].masked_fill_(idle, 0.0)


def bench_trained(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    if device.type != "cpu":
        raise PacoError("the trained case measures CPU subnormal arithmetic; use --device cpu")
    if args.checkpoint is not None:
        ckpt, file = load_checkpoint(args.checkpoint)
        trained = agent_from_checkpoint(ckpt, file)
        source = str(file)
    else:
        trained = make_agent(size_config(args.size), "paco", device)
        source = f"a fresh {args.size} agent aged by age_like_training"
    t = trained.num_tasks
    per_task = max(1, trained.cfg.batch_size // t)
    batches = [random_batch(t, per_task, device, seed) for seed in range(4)]
    torch.manual_seed(0)
    fresh = MultiTaskSAC(trained.cfg, t, OBS_DIM, ACTION_DIM)
    if args.checkpoint is None:
        age_like_training(trained, batches[0])
    count = subnormal_count(trained)
    agents = {"trained": trained, "fresh": fresh}
    agents |= {f"{name}_no_flush": copy.deepcopy(a) for name, a in agents.items()}

    def side(agent: MultiTaskSAC, flush: bool) -> Callable[[], object]:
        update = cycling(agent.update, batches)

        if flush:
            return update

        def call() -> object:
            with subnormals_kept():
                return update()
        return call

    sides = {name: side(a, not name.endswith("_no_flush")) for name, a in agents.items()}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the flush flags of this thread then govern every op
    try:
        out = timed(args, device, sides, {"ratio": ("trained", "fresh"),
                                          "ratio_no_flush": ("trained_no_flush", "fresh_no_flush")})
    finally:
        torch.set_num_threads(threads)
    return out | {"trained_agent": source, "update_threads": 1,
                  "subnormal_values": {"trained": count[0], "all": count[1],
                                       "after_no_flush_updates": subnormal_count(
                                           agents["trained_no_flush"])[0]},
                  "shape": {"tasks": t, "per_task_batch": per_task,
                            "hidden": list(trained.cfg.hidden), "K": trained.cfg.num_groups}}
