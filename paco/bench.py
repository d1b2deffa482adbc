"""``paco bench``: what PaCo costs, against a plain MLP, Multi-Task SAC and raw env stepping.

Cases, each at ``paper`` size (MT10: 10 tasks × 128, hidden [400, 400, 400], K = 5),
``quick`` size (the ``quick`` preset: 3 tasks × 128, [128, 128], K = 3) or ``tiny`` (the
``smoke`` preset, for tests):

- ``layer``: forward + backward of the critic-shaped compositional MLP in its grouped form,
  against a plain ``nn.Linear`` MLP of the same widths on the same total batch, and against
  the per-sample form of the official code (every sample expanded K-fold through the K groups,
  outputs mixed with w). ``ratio`` = grouped / plain, ``ratio_per_sample`` = per-sample /
  grouped.
- ``update``: one ``MultiTaskSAC.update`` of variant ``paco`` against variant ``mtsac`` of the
  same width, on the same batch. ``ratio`` = paco / mtsac.
- ``collect``: one vector step as the trainer takes it (actor actions, then ``envs.step``)
  against raw ``gym.make_vec`` stepping of the same tasks with random actions.
  ``ratio`` = raw time / trainer time, the share of raw throughput the trainer keeps;
  ``ratio_mtsac`` is the same with a Multi-Task SAC actor, for comparison.
- ``train``: short real runs of the size's preset; env steps/s and the share of wall time in
  each phase of the loop (``log``: the training curves). ``ratio`` = trainer env steps/s /
  raw env steps/s. ``--no-tensorboard`` runs them without TensorBoard logging.

The sides of a case run in one process, alternating (ABAB, then BABA) after a warm-up. Each
round times a block of iterations per side; a case reports per-side medians over the rounds,
and its ratios are medians of the per-round ratios, so that load which drifts between rounds
cancels out.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from paco.counts import count

if TYPE_CHECKING:
    import gymnasium as gym
    import torch
    from torch import Tensor, nn

    from paco.agent import MultiTaskSAC
    from paco.config import TrainConfig
    from paco.nn import CompositionalMLP

CASES = ("layer", "update", "collect", "train", "trained")
SIZES = {"paper": "paper", "quick": "quick", "tiny": "smoke"}
"""Bench size -> the training preset whose tasks, widths, K and batch it uses."""
TARGETS: dict[str, dict[str, tuple[str, float]]] = {
    "layer": {"ratio": ("<=", 1.15), "ratio_per_sample": (">=", 3.0)},
    "update": {"ratio": ("<=", 1.2)},
    "collect": {"ratio": (">=", 0.85)},
    "train": {},
    "trained": {"ratio": ("<=", 1.05)},
}
TRAIN_STEPS = {"paper": (50, 100), "quick": (200, 300), "tiny": (10, 20)}
"""Per size: (exploration, learning) vector steps of each short ``train`` run."""
TRAIN_RUNS = {"paper": 3, "quick": 3, "tiny": 1}
"""Per size: at most this many short runs in the train case (each builds its envs afresh)."""
BLOCK_SECONDS = {"paper": 0.25, "quick": 0.15, "tiny": 0.01}
"""Per size: about how long one timed block of one side lasts."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``paco bench`` flags (no heavy imports here)."""
    parser.add_argument("--case", action="append", choices=CASES,
                        help="case to run (repeatable; default: all)")
    parser.add_argument("--size", choices=list(SIZES), default="quick",
                        help="paper (MT10 widths), quick (the quick preset) or tiny (seconds, "
                             "for tests); default quick")
    parser.add_argument("--repeats", type=count,
                        help="timed rounds per case, or short runs for the train case "
                             "(at most 3) (default: 10, tiny: 3)")
    parser.add_argument("--warmup", type=count, default=3,
                        help="untimed iterations of each side first; default 3")
    parser.add_argument("--json", action="store_true",
                        help="print a JSON list, one object per case, instead of a table")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda; default auto")
    parser.add_argument("--threads", type=count, help="torch CPU threads (default: torch's)")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the networks of both sides (layer and update cases)")
    parser.add_argument("--cuda-graph", action="store_true",
                        help="update case: replay both updates as captured CUDA graphs (CUDA)")
    parser.add_argument("--checkpoint", type=Path,
                        help="trained case: a run folder or checkpoint whose agent to time "
                             "(default: a fresh agent aged as training ages it)")
    parser.add_argument("--vector-strategy", choices=["sync", "async"],
                        help="collect and train: sync or async vector envs (default: preset's)")
    parser.add_argument("--no-tensorboard", action="store_true",
                        help="train: run without the TensorBoard training curves")


def run(args: argparse.Namespace) -> int:
    """Run the chosen cases and print their table (or JSON)."""
    import torch

    from paco.errors import PacoError
    from paco.train import resolve_device

    if args.repeats is None:
        args.repeats = 3 if args.size == "tiny" else 10
    if args.repeats < 1 or args.warmup < 0:
        raise PacoError("--repeats must be >= 1 and --warmup >= 0")
    if args.threads is not None:
        if args.threads < 1:
            raise PacoError("--threads must be >= 1")
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    if args.cuda_graph and device.type != "cuda":
        raise PacoError("--cuda-graph needs a CUDA device (--device cuda)")
    results = []
    for case in dict.fromkeys(args.case or CASES):
        print(f"paco bench: {case} ({args.size}, {device})...", file=sys.stderr)
        result = _CASE_FUNCTIONS[case](args, device)
        results.append(_finish(case, args, device, result))
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print(format_table(results))
    return 0


# ----------------------------------------------------------------------------- timing


def interleaved(
    sides: dict[str, Callable[[], object]],
    repeats: int,
    warmup: int,
    block_seconds: float,
    sync: Callable[[], None],
    block: int | None = None,
) -> tuple[dict[str, list[float]], dict[str, list[float]], dict[str, int]]:
    """Wall and CPU seconds per iteration of each side, one value per round; block sizes.

    After ``warmup`` untimed calls of each side, one call per side sizes its block to about
    ``block_seconds`` (or every block is ``block`` calls); then rounds alternate the order of
    the sides. CPU time is this process's (all its threads), so on a shared machine it
    leaves out time spent waiting for a core.
    """
    for fn in sides.values():
        for _ in range(warmup):
            fn()
    sync()
    blocks = dict.fromkeys(sides, block or 1)
    if block is None:
        for name, fn in sides.items():
            start = time.perf_counter()
            fn()
            sync()
            took = time.perf_counter() - start
            blocks[name] = max(1, min(10_000, round(block_seconds / max(took, 1e-9))))
    wall: dict[str, list[float]] = {name: [] for name in sides}
    cpu: dict[str, list[float]] = {name: [] for name in sides}
    names = list(sides)
    for r in range(repeats):
        for name in names if r % 2 == 0 else names[::-1]:
            fn, n = sides[name], blocks[name]
            sync()
            start, start_cpu = time.perf_counter(), time.process_time()
            for _ in range(n):
                fn()
            sync()
            wall[name].append((time.perf_counter() - start) / n)
            cpu[name].append((time.process_time() - start_cpu) / n)
    return wall, cpu, blocks


def paired_ratio(num: list[float], den: list[float]) -> float:
    """The median over rounds of num / den."""
    return statistics.median(a / b for a, b in zip(num, den, strict=True))


def _timed(
    args: argparse.Namespace,
    device: torch.device,
    sides: dict[str, Callable[[], object]],
    ratios: dict[str, tuple[str, str]],
    block: int | None = None,
    **fields: Any,
) -> dict[str, Any]:
    """Time the sides interleaved; medians, and each ratio (numerator side, denominator side)."""
    wall, cpu, blocks = interleaved(sides, args.repeats, args.warmup, BLOCK_SECONDS[args.size],
                                    _sync_for(device), block)
    out: dict[str, Any] = {
        "median_ms": {k: statistics.median(v) * 1e3 for k, v in wall.items()},
        "median_cpu_ms": {k: statistics.median(v) * 1e3 for k, v in cpu.items()},
    }
    for key, (num, den) in ratios.items():
        out[key] = paired_ratio(wall[num], wall[den])
        out[f"cpu_{key}"] = paired_ratio(cpu[num], cpu[den])
    out["ratio_definition"] = "; ".join(f"{k} = {n} / {d}" for k, (n, d) in ratios.items())
    return out | {"iterations_per_round": blocks} | fields


def _sync_for(device: torch.device) -> Callable[[], None]:
    import torch

    if device.type == "cuda":
        return torch.cuda.synchronize
    return lambda: None


# ----------------------------------------------------------------------------- layer


def per_sample_forward(mlp: CompositionalMLP, x: Tensor, w: Tensor) -> Tensor:
    """The official code's form of a compositional MLP: each sample expanded K-fold.

    x is ``(N, in)`` and w ``(N, K)``, one compositional vector per sample. Each layer runs
    every sample through all K parameter groups and mixes the K outputs with the sample's w,
    so a layer costs K times a plain one. It is the benchmark's baseline, not used in training.
    """
    import torch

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
    from torch import nn

    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


def _bench_layer(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    import torch

    from paco.envs import ACTION_DIM, OBS_DIM
    from paco.nn import CompositionalMLP

    cfg = _config(args.size)
    tasks, k, hidden = _num_tasks(cfg), cfg.agent.num_groups, list(cfg.agent.hidden)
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
    return _timed(args, device, sides,
                  {"ratio": ("grouped", "plain"), "ratio_per_sample": ("per_sample", "grouped")},
                  shape={"tasks": tasks, "per_task_batch": per_task, "widths": sizes, "K": k})


# ----------------------------------------------------------------------------- update


def make_agent(cfg: TrainConfig, variant: str, device: torch.device) -> MultiTaskSAC:
    """A fresh agent of the config's widths, of the given variant, on the device."""
    from paco.agent import MultiTaskSAC
    from paco.config import VARIANTS
    from paco.envs import ACTION_DIM, OBS_DIM

    agent_cfg = replace(cfg.agent, **VARIANTS[variant])
    return MultiTaskSAC(agent_cfg, _num_tasks(cfg), OBS_DIM, ACTION_DIM).to(device)


def random_batch(num_tasks: int, per_task: int, device: torch.device | str = "cpu",
                 seed: int = 0) -> dict[str, Tensor]:
    """A batch grouped by task, ``(T, B, ...)``, of plausible random transitions."""
    import torch

    from paco.envs import ACTION_DIM, OBS_DIM

    g = torch.Generator().manual_seed(seed)
    t, b = num_tasks, per_task
    batch = {
        "obs": torch.randn(t, b, OBS_DIM, generator=g),
        "action": torch.rand(t, b, ACTION_DIM, generator=g) * 2 - 1,
        "reward": torch.rand(t, b, generator=g),
        "next_obs": torch.randn(t, b, OBS_DIM, generator=g),
        "done": (torch.rand(t, b, generator=g) < 0.01).float(),
    }
    return {k: v.to(device) for k, v in batch.items()}


def compile_networks(agent: MultiTaskSAC) -> None:
    """torch.compile the agent's networks in place (their modules and names stay)."""
    for net in (agent.actor.net, agent.critic.q1, agent.critic.q2,
                agent.critic_target.q1, agent.critic_target.q2):
        net.compile()


def _bench_update(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    import torch

    cfg = _config(args.size)
    t = _num_tasks(cfg)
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
            from paco.fastpath import GraphedUpdate

            update = GraphedUpdate(agent, batches[0])
        sides[variant] = _cycling(update, batches)
    shape = {"tasks": t, "per_task_batch": per_task,
             "hidden": list(cfg.agent.hidden), "K": cfg.agent.num_groups}
    return _timed(args, device, sides, {"ratio": ("paco", "mtsac")}, shape=shape,
                  cuda_graph=bool(args.cuda_graph))


def _cycling(fn: Callable[[Any], object], items: list[Any]) -> Callable[[], object]:
    """A no-argument call of ``fn`` on the next of ``items``, round and round."""
    state = {"i": 0}

    def call() -> object:
        state["i"] = (state["i"] + 1) % len(items)
        return fn(items[state["i"]])

    return call


# ----------------------------------------------------------------------------- collect


def raw_vector_env(cfg: TrainConfig, seed: int) -> gym.vector.VectorEnv:
    """The same tasks through ``gym.make_vec`` (Meta-World's own vector entry point)."""
    import gymnasium as gym

    from paco.envs import task_list

    return gym.make_vec(
        "Meta-World/custom-mt-envs",
        vector_strategy=cfg.env.vector_strategy,
        envs_list=list(task_list(cfg.env)),
        seed=seed,
        max_episode_steps=cfg.env.episode_length,
        reward_function_version=cfg.env.reward_version,
    )


def _bench_collect(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    import numpy as np
    import torch

    from paco.envs import make_vector_env, task_list
    from paco.fastpath import one_blas_thread

    cfg = _config(args.size, args.vector_strategy)
    torch.manual_seed(0)
    agents = {"trainer": make_agent(cfg, "paco", device),
              "trainer_mtsac": make_agent(cfg, "mtsac", device)}
    envs = make_vector_env(task_list(cfg.env), cfg.env, cfg.seed)
    raw = raw_vector_env(cfg, cfg.seed)
    state = {"obs": envs.reset(seed=cfg.seed)[0]}
    raw.reset(seed=cfg.seed)
    raw.action_space.seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)

    def trainer_step(agent: MultiTaskSAC) -> Callable[[], None]:
        def step() -> None:
            state["obs"] = envs.step(agent.explore(state["obs"], rng))[0]
        return step

    def raw_step() -> None:
        raw.step(raw.action_space.sample())

    sides = {name: trainer_step(agent) for name, agent in agents.items()} | {"raw": raw_step}
    shape = {"tasks": _num_tasks(cfg), "vector_strategy": cfg.env.vector_strategy}
    try:
        with one_blas_thread():
            # A block of one episode per side: a step's cost depends on where in the
            # episode it falls, and every block then covers each point once.
            out = _timed(args, device, sides,
                         {"ratio": ("raw", "trainer"), "ratio_mtsac": ("raw", "trainer_mtsac")},
                         block=cfg.env.episode_length, shape=shape)
    finally:
        envs.close()
        raw.close()
    if cfg.env.vector_strategy == "async":  # the envs' CPU time is in their subprocesses
        out["median_cpu_ms"] = out["cpu_ratio"] = out["cpu_ratio_mtsac"] = None
    return out


# ----------------------------------------------------------------------------- train

def _bench_train(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    from paco.train import PHASES, train

    base = _config(args.size, args.vector_strategy)
    tasks = _num_tasks(base)
    explore, learn = TRAIN_STEPS[args.size]
    cfg = replace(
        base,
        total_steps=(explore + learn) * tasks,
        exploration_steps=explore,
        eval_every=(explore + learn) * tasks,
        eval_episodes=1,
        device=str(device),
        log=replace(base.log, tensorboard=not args.no_tensorboard),
    )
    raw_seconds: list[float] = []
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="paco-bench-") as tmp:
        for r in range(min(args.repeats, TRAIN_RUNS[args.size])):
            raw_seconds.append(_raw_seconds_per_step(cfg, min(explore + learn, 300)))
            timings: dict[str, float] = {}
            start = time.perf_counter()
            train(cfg, Path(tmp) / f"run{r}", progress=False, timings=timings)
            wall = time.perf_counter() - start
            runs.append({"wall": wall, "loop": sum(timings.values()), "timings": timings})
    vsteps = explore + learn
    loop_per_vstep = [run["loop"] / vsteps for run in runs]
    phase_ms = {p: statistics.median(run["timings"].get(p, 0.0) for run in runs) * 1e3
                for p in PHASES}
    share = {p: ms / sum(phase_ms.values()) for p, ms in phase_ms.items()}
    steps_per_s = statistics.median(tasks / s for s in loop_per_vstep)
    raw_per_s = statistics.median(tasks / s for s in raw_seconds)
    return {
        "median_ms": {"trainer_per_vstep": statistics.median(loop_per_vstep) * 1e3,
                      "raw_per_vstep": statistics.median(raw_seconds) * 1e3},
        "ratio": paired_ratio(raw_seconds, loop_per_vstep),
        "ratio_definition": "ratio = trainer env steps/s (whole loop) / raw env steps/s",
        "shape": {"tasks": tasks, "exploration_vsteps": explore, "learning_vsteps": learn,
                  "eval_episodes": 1, "preset": SIZES[args.size],
                  "tensorboard": cfg.log.tensorboard, "log_every": cfg.log.every},
        "env_steps_per_s": steps_per_s,
        "raw_env_steps_per_s": raw_per_s,
        "share": share,
        "phase_ms_per_run": phase_ms,
        "projected_full_run_hours": _projected_hours(base, runs, explore, learn),
        "startup_s": statistics.median(run["wall"] - run["loop"] for run in runs),
    }


def _raw_seconds_per_step(cfg: TrainConfig, steps: int) -> float:
    """Seconds per raw vector step with random actions, after one untimed step."""
    env = raw_vector_env(cfg, cfg.seed)
    try:
        env.reset(seed=cfg.seed)
        env.step(env.action_space.sample())
        start = time.perf_counter()
        for _ in range(steps):
            env.step(env.action_space.sample())
        return (time.perf_counter() - start) / steps
    finally:
        env.close()


def _projected_hours(base: TrainConfig, runs: list[dict[str, Any]], explore: int,
                     learn: int) -> float:
    """The preset's full run, from the short runs' median cost of each phase.

    Per vector step: env, store, the training curves' points (at the short run's own rate,
    which is at least one point a run) and loop overhead in every step, sample and update in
    learning steps, act in every step where the warm-up acts with the policy and in learning
    steps where it acts uniformly; evaluation per evaluated episode step (one episode per
    short run).
    """
    tasks = _num_tasks(base)

    def med(phase: str) -> float:
        return statistics.median(run["timings"].get(phase, 0.0) for run in runs)

    policy_warmup = base.warmup_actions == "policy"
    every = (med("env") + med("store") + med("log") + med("other")) / (explore + learn)
    act = med("act") / (explore + learn if policy_warmup else learn)
    learning = (med("sample") + med("update")) / learn
    eval_step = med("eval") / base.env.episode_length
    total = -(-base.total_steps // tasks)
    learn_total = max(0, total - base.exploration_steps)
    acting = total if policy_warmup else learn_total
    evals = base.total_steps // base.eval_every
    eval_steps = evals * base.eval_episodes * base.env.episode_length
    return (total * every + acting * act + learn_total * learning
            + eval_steps * eval_step) / 3600


# ----------------------------------------------------------------------------- trained

DEAD_UNIT_SHARE = 0.15
"""Share of hidden units `age_like_training` kills in each hidden layer."""


@contextlib.contextmanager
def subnormals_kept() -> Iterator[None]:
    """This thread's arithmetic keeps subnormal floats inside the block (paco flushes them
    everywhere else, see `paco.fastpath.flush_subnormals`)."""
    import torch

    torch.set_flush_denormal(False)
    try:
        yield
    finally:
        torch.set_flush_denormal(True)


@subnormals_kept()
def subnormal_count(agent: MultiTaskSAC) -> tuple[int, int]:
    """(subnormal, all) float values among the agent's tensors and its Adam states."""
    import torch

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
    import torch

    from paco.nn import CompositionalLinear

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


def _bench_trained(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    import copy

    import torch

    from paco.agent import MultiTaskSAC
    from paco.envs import ACTION_DIM, OBS_DIM
    from paco.errors import PacoError
    from paco.policy import agent_from_checkpoint, load_checkpoint

    if device.type != "cpu":
        raise PacoError("the trained case measures CPU subnormal arithmetic; use --device cpu")
    if args.checkpoint is not None:
        ckpt, file = load_checkpoint(args.checkpoint)
        trained = agent_from_checkpoint(ckpt, file)
        source = str(file)
    else:
        trained = make_agent(_config(args.size), "paco", device)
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
        update = _cycling(agent.update, batches)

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
        out = _timed(args, device, sides, {"ratio": ("trained", "fresh"),
                                           "ratio_no_flush": ("trained_no_flush", "fresh_no_flush")})
    finally:
        torch.set_num_threads(threads)
    return out | {"trained_agent": source, "update_threads": 1,
                  "subnormal_values": {"trained": count[0], "all": count[1],
                                       "after_no_flush_updates": subnormal_count(
                                           agents["trained_no_flush"])[0]},
                  "shape": {"tasks": t, "per_task_batch": per_task,
                            "hidden": list(trained.cfg.hidden), "K": trained.cfg.num_groups}}


# ----------------------------------------------------------------------------- report


def _config(size: str, vector_strategy: str | None = None) -> TrainConfig:
    from paco.config import preset

    cfg = preset(SIZES[size])
    if vector_strategy:
        cfg = replace(cfg, env=replace(cfg.env, vector_strategy=vector_strategy))
    return cfg


def _num_tasks(cfg: TrainConfig) -> int:
    from paco.envs import task_list

    return len(task_list(cfg.env))


_CASE_FUNCTIONS: dict[str, Callable[[argparse.Namespace, Any], dict[str, Any]]] = {
    "layer": _bench_layer,
    "update": _bench_update,
    "collect": _bench_collect,
    "train": _bench_train,
    "trained": _bench_trained,
}


def _finish(case: str, args: argparse.Namespace, device: Any, result: dict[str, Any]
            ) -> dict[str, Any]:
    """The case's JSON object: medians, ratios, targets, and the conditions it ran under."""
    import torch

    out: dict[str, Any] = {"case": case, "size": args.size, "device": str(device)}
    out |= result
    met = {}
    for key, (op, bound) in TARGETS[case].items():
        met[key] = out[key] <= bound if op == "<=" else out[key] >= bound
    out["targets"] = {k: f"{op} {bound:g}" for k, (op, bound) in TARGETS[case].items()}
    out["met"] = met
    out["repeats"] = args.repeats
    out["compile"] = bool(args.compile)
    out["threads"] = torch.get_num_threads()
    out["load_avg_1min"] = os.getloadavg()[0]
    out["torch"] = torch.__version__
    return out


def format_table(results: list[dict[str, Any]]) -> str:
    """One line per side of each case: median wall and CPU time; the case's ratios, targets."""
    lines = [f"{'case':<8} {'size':<6} {'side':<18} {'wall ms':>9} {'cpu ms':>9}  ratios"]
    for r in results:
        ratios = []
        for key in ("ratio", "ratio_per_sample", "ratio_mtsac", "ratio_no_flush"):
            if key not in r:
                continue
            text = f"{key}={r[key]:.3f}"
            if r.get(f"cpu_{key}") is not None:
                text += f" (cpu {r[f'cpu_{key}']:.3f})"
            if key in r["targets"]:
                text += f" target {r['targets'][key]}: {'met' if r['met'][key] else 'NOT met'}"
            ratios.append(text)
        cpu = r.get("median_cpu_ms") or {}
        for i, (side, ms) in enumerate(r["median_ms"].items()):
            head = f"{r['case']:<8} {r['size']:<6}" if i == 0 else " " * 15
            cpu_ms = f"{cpu[side]:9.3f}" if side in cpu else f"{'':9}"
            lines.append(f"{head} {side:<18} {ms:9.3f} {cpu_ms}  {'; '.join(ratios) if i == 0 else ''}")
        if r["case"] == "train":
            share = ", ".join(f"{p} {v:.0%}" for p, v in r["share"].items())
            lines.append(f"{'':15} {r['env_steps_per_s']:.0f} env steps/s "
                         f"(raw {r['raw_env_steps_per_s']:.0f}); wall time: {share}")
            lines.append(f"{'':15} projected full {r['shape']['preset']} run: "
                         f"{r['projected_full_run_hours']:.1f} h")
    threads = results[0]["threads"] if results else "?"
    lines.append(f"({threads} torch threads; 1-min load average {os.getloadavg()[0]:.1f}; "
                 "ratios are medians of per-round ratios)")
    return "\n".join(lines)
