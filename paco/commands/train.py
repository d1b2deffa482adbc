"""``paco train``: its options, the config they describe, and the run they start, resume or
continue in a new folder. The config and its tasks are checked before torch, Meta-World or a
checkpoint loads."""

from __future__ import annotations

import argparse
import contextlib
import sys
import textwrap
import time
from collections.abc import Callable, Collection
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from paco.commands.eval import best_note
from paco.config import (
    EVAL_SEED,
    PRESETS,
    TrainConfig,
    apply_overrides,
    field_docs,
    flatten,
    load_toml,
    parse_set,
    preset,
    to_dict,
    validate,
    variant_name,
)
from paco.counts import count
from paco.errors import PacoError
from paco.helptext import plain_text
from paco.task_names import resolve_task, task_list

if TYPE_CHECKING:
    from paco.train import FaultInjection

DEFAULT_PRESET = "paper"


def preset_default(key: str) -> str:
    """``(default: the preset's; paper: VALUE)`` for the dotted config ``key``."""
    value = flatten(to_dict(PRESETS[DEFAULT_PRESET]))[key]
    shown = f"{value:,}" if isinstance(value, int) and not isinstance(value, bool) else value
    return f"(default: the preset's; {DEFAULT_PRESET}: {shown})"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``paco train``'s description, its epilog (the presets and every config key) and its
    options."""
    rows = "\n".join(
        f"  {name:<32} {tp:<12} {default}"
        + "".join(f"\n      {line}" for line in textwrap.wrap(plain_text(doc), 82))
        for name, tp, default, doc in field_docs())
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.description = (
        "Train a multi-task SAC agent with compositional networks on Meta-World v3.\n"
        "Settings apply in this order: --preset, --config FILE.toml, --set key=value, "
        "then the flags below."
    )
    p.epilog = (
        f"presets: {', '.join(PRESETS)} (default: paper = Tables 7 and 8, MT10-rand, with\n"
        "  the official code's settings where the appendix gives none; see README)\n"
        "  quick: reach, handle-press, window-close; about 17 minutes on a 2-core CPU\n"
        "  quick-official: quick with the official code's settings, as paper has them\n"
        "  transfer: reach, door-open, drawer-open (fixed goals), the base of the paper's\n"
        "    transfer experiment; 1.8M steps\n"
        "  smoke: a few hundred steps, for tests\n"
        "  quick and smoke use paco's CPU settings where the official code differs (the\n"
        "  manual's official settings page lists both)\n\n"
        f"config keys for --set and --config (name, type, default in the paper preset):\n{rows}"
    )
    add_train_options(p)


def add_train_options(p: argparse._ActionsContainer, *,
                      skip: Collection[str] = ()) -> list[argparse.Action]:
    """Add ``paco train``'s options to ``p``, all but the dests in ``skip``; return them.

    ``paco sweep`` adds them to its own parser and passes them on to every trial.
    """
    added: list[argparse.Action] = []

    def add(*flags: str, **kwargs: Any) -> None:
        if flags[0].lstrip("-").replace("-", "_") not in skip:
            added.append(p.add_argument(*flags, **kwargs))

    _add_config_options(add)
    _add_run_options(add)
    return added


def _add_config_options(add: Callable[..., None]) -> None:
    """The options that choose the config: preset, files, keys, tasks, method, sizes."""
    paper_variant = variant_name(PRESETS[DEFAULT_PRESET].agent)
    add("--preset", help=f"named configuration, listed below (default: {DEFAULT_PRESET})")
    add("--config", type=Path,
        help="TOML file whose [env], [agent] and [log] tables and top-level keys override the "
             "preset's (default: none)")
    add("--set", action="append", default=[], metavar="KEY=VALUE",
        help="override one config key, e.g. --set agent.num_groups=3 (repeatable; default: none)")
    add("--benchmark", choices=["mt10", "mt50"],
        help="train on this Meta-World benchmark's 10 or 50 tasks, in place of the preset's task "
             f"list {preset_default('env.benchmark')}")
    add("--tasks", help="comma-separated Meta-World tasks, in place of --benchmark's "
                        "(default: the preset's; paper: none, so its benchmark's)")
    add("--goals", choices=["random", "fixed"],
        help="random: a new goal of the task's 50 every episode (MT10-rand); fixed: one goal per "
             f"task (MT10-fixed) {preset_default('env.goals')}")
    add("--variant", choices=["paco", "maskout", "vanilla", "mtsac"],
        help="the method: paco (PaCo: a task with an extreme loss is masked out and its w "
             "reset), maskout (masked only), vanilla (neither), mtsac (Multi-Task SAC: one MLP "
             f"with a one-hot task input) (default: the preset's; {DEFAULT_PRESET}: "
             f"{paper_variant})")
    add("--steps", type=count,
        help=f"total env steps over all tasks {preset_default('total_steps')}")
    add("--seed", type=count,
        help="seed of the networks' initialisation, the sampling and the episodes' "
             f"goals {preset_default('seed')}")
    add("--device", help=f"auto (a GPU if torch sees one), cpu, cuda or cuda:N "
                         f"{preset_default('device')}")
    add("--episode-length", type=count,
        help="env steps per episode; the paper used 150, Meta-World 3's own is 500 "
             f"{preset_default('env.episode_length')}")
    add("--eval-every", type=count,
        help=f"env steps between evaluations (and checkpoints) {preset_default('eval_every')}")
    add("--eval-episodes", type=count,
        help=f"evaluation episodes per task {preset_default('eval_episodes')}")


def _add_run_options(add: Callable[..., None]) -> None:
    """The options of the run itself: what it stores and logs, its folder, resuming, faults."""
    add("--save-buffer", action="store_true",
        help="store the replay buffer in checkpoints (exact resume, larger files)")
    add("--log-every", type=count,
        help=f"env steps between points of the training curves {preset_default('log.every')}")
    add("--no-tensorboard", action="store_true",
        help="write no TensorBoard event files (RUN/tb/, on by default)")
    add("--wandb", action="store_true",
        help="log the training curves to Weights & Biases too (pip install -e '.[wandb]'; "
             "WANDB_MODE=offline works without network)")
    add("--wandb-project", help=f"W&B project {preset_default('log.wandb_project')}")
    add("--wandb-group", help="W&B run group (default: none; paco sweep: the sweep's name)")
    add("--run-dir", type=Path, help="run folder (default: checkpoints/<run name>)")
    add("--resume", type=Path, metavar="RUN_DIR",
        help="continue a stopped run (or a shipped base, by name); with --run-dir, continue "
             "it in that new folder and leave RUN_DIR as it is (default: start a new run)")
    add("--overwrite", action="store_true", help="replace an existing --run-dir")
    add("--inject-fault", metavar="TASK@STEP:SCALE",
        help="multiply TASK's critic loss by SCALE from env step STEP on, for stability tests "
             "(default: none)")
    add("--no-progress", action="store_true", help="hide the progress bar")


def train_config_from_args(args: argparse.Namespace, base: TrainConfig | None = None) -> TrainConfig:
    """The `TrainConfig` that a ``paco train`` command line describes: its options applied to
    ``base``, or to ``--preset`` (default paper) when there is none."""
    cfg = base if base is not None else preset(args.preset or DEFAULT_PRESET)
    if args.config:
        cfg = apply_overrides(cfg, load_toml(args.config))
    cfg = apply_overrides(cfg, parse_set(args.set))
    flags = {
        "env.benchmark": args.benchmark,
        "env.goals": args.goals,
        "agent.variant": args.variant,
        "total_steps": args.steps,
        "seed": args.seed,
        "device": args.device,
        "env.episode_length": args.episode_length,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "log.every": args.log_every,
        "log.wandb_project": args.wandb_project,
        "log.wandb_group": args.wandb_group,
    }
    if args.save_buffer:
        flags["save_buffer"] = True
    if args.no_tensorboard:
        flags["log.tensorboard"] = False
    if args.wandb:
        flags["log.wandb"] = True
    if args.tasks is not None:
        flags["env.tasks"] = [t for t in args.tasks.split(",") if t.strip()]
        if not flags["env.tasks"]:
            raise PacoError("--tasks needs at least one task name")
    elif args.benchmark:
        flags["env.tasks"] = []
    cfg = apply_overrides(cfg, {k: v for k, v in flags.items() if v is not None})
    cfg = validate(cfg)
    resolved = task_list(cfg.env)  # resolves aliases once, with the notice
    if cfg.env.tasks:
        cfg = apply_overrides(cfg, {"env.tasks": list(resolved)})
    return cfg


def parse_fault(text: str | None, tasks: list[str]) -> FaultInjection | None:
    """``--inject-fault TASK@STEP:SCALE`` for a run of ``tasks``, checked before paco.train
    (which holds `FaultInjection`) is imported; None without the option."""
    if text is None:
        return None
    try:
        task, rest = text.split("@")
        step, scale = rest.split(":")
        task, at_step, factor = resolve_task(task), count(step), float(scale)
    except ValueError:
        raise PacoError(f"--inject-fault expects TASK@STEP:SCALE, got {text!r}") from None
    if not 0 < factor <= 1e38 or at_step < 0:
        raise PacoError("--inject-fault needs STEP >= 0 and 0 < SCALE <= 1e38")
    if task not in tasks:
        raise PacoError(f"--inject-fault task {task} is not one of the run's tasks")
    from paco.train import FaultInjection

    return FaultInjection(task, at_step, factor)


REWARD_FIELDS = ("reward_version", "drawer_open_weights")
"""The ``env.*`` settings a run continued in a new folder may change: they change the reward,
not the learner, so the policy carries over and only its replay buffer (whose rewards are
stale) is dropped."""


def resumed_config(args: argparse.Namespace, saved: TrainConfig, fork: bool = False) -> TrainConfig:
    """The saved config of a run to resume, with ``--steps`` and the logging options if given.

    A resumed run keeps its config, so other options must describe the same run (``paco
    sweep`` repeats a trial's options when it resumes it); one that changes it is an error.
    What is logged (``log.*``: --log-every, --no-tensorboard, --wandb...) changes no result,
    so it may change. A ``fork`` (a run continued in a new folder) may also change the reward
    (`REWARD_FIELDS`).
    """
    asked = train_config_from_args(args, base=None if args.preset else saved)
    old, new = flatten(to_dict(saved)), flatten(to_dict(asked))
    reward = {f"env.{name}" for name in REWARD_FIELDS}
    changed = [k for k in new if new[k] != old.get(k) and not k.startswith("log.")
               and not (fork and k in reward)
               and not (k == "total_steps" and args.steps is not None)]
    if changed:
        hint = ("; to go on with another reward, continue it in a new folder: --run-dir NEW"
                if reward & set(changed) else "")
        listed = ", ".join(f"{k} (the run has {old.get(k)!r})" for k in changed)
        raise PacoError(f"a resumed run keeps its config, and the options given change {listed};"
                        f" drop them (only --steps may change its length){hint}")
    steps = saved.total_steps if args.steps is None else args.steps
    env = replace(saved.env, **{name: getattr(asked.env, name) for name in REWARD_FIELDS}) \
        if fork else saved.env
    return validate(replace(saved, total_steps=steps, log=asked.log, env=env))


def run(args: argparse.Namespace) -> int:
    """Check the command line, train, then print the final and the best checkpoint's tables.

    A new run's config, tasks and --inject-fault are checked before torch or Meta-World loads;
    a resumed run's need its saved config, so its checkpoint's modules load first."""
    if args.resume:
        source, run_dir, fork, cfg = _resumed_run(args)
    else:
        source, fork, cfg = None, False, train_config_from_args(args)
    tasks = list(task_list(cfg.env))
    fault = parse_fault(args.inject_fault, tasks)
    from paco.bases import refuse_shipped
    from paco.evaluate import format_table
    from paco.run_folder import DEFAULT_ROOT, fork_run, writing
    from paco.train import train

    if not args.resume:
        if args.run_dir is not None:
            refuse_shipped(args.run_dir, "--run-dir")
        run_dir = args.run_dir or DEFAULT_ROOT / _run_name(args.preset or DEFAULT_PRESET, cfg)
        note = cost_note(args.preset or DEFAULT_PRESET, cfg, len(tasks))
        if note:
            print(note, file=sys.stderr)
    # a fork's copy and its training are written under one lock, so no other process comes between
    with writing(run_dir) if fork else contextlib.nullcontext():
        if fork:
            fork_run(source, run_dir, overwrite=args.overwrite, config=cfg)
        result = train(cfg, run_dir, resume=bool(args.resume), overwrite=args.overwrite,
                       progress=not args.no_progress, fault=fault)
    if result.stopped_by_signal is not None:
        print(f"stopped at {result.env_steps} env steps; continue with "
              f"`paco train --resume {run_dir}`", file=sys.stderr)
        return 128 + result.stopped_by_signal
    print(f"\nfinal evaluation after {result.env_steps} env steps "
          f"({result.wall_time / 60:.1f} min):")
    print(format_table(result.tasks, result.success, result.mean_return, result.distinct,
                       cfg.eval_episodes))
    report_best(run_dir, cfg.eval_episodes)
    print(f"\nrun folder: {run_dir}")
    return 0


def _resumed_run(args: argparse.Namespace) -> tuple[Path, Path, bool, TrainConfig]:
    """``--resume RUN_DIR``: the run continued, the folder it goes on in, whether that is a new
    folder (a fork), and the config it goes on with."""
    from paco.bases import is_shipped, named, refuse_shipped
    from paco.run_folder import read_run_config

    if args.run_dir is not None:
        refuse_shipped(args.run_dir, "--run-dir")
    source = named(args.resume)
    fork = args.run_dir is not None and args.run_dir.resolve() != source.resolve()
    if not fork and is_shipped(source):
        raise PacoError(f"{source} is a base shipped with paco, which paco train does not "
                        f"change; continue it in a folder of your own: --resume "
                        f"{args.resume} --run-dir checkpoints/NAME")
    cfg = resumed_config(args, read_run_config(source), fork=fork)
    return source, args.run_dir if fork else source, fork, cfg


def report_best(run_dir: Path, episodes: int) -> None:
    """The run's best checkpoint, measured as ``paco eval --best`` does (on other episodes than
    those it was chosen on, as many as the final table's), and how to use it."""
    from paco.checkpoint import best_checkpoint
    from paco.policy import evaluate_policy, load

    if not best_checkpoint(run_dir).exists():
        return
    start = time.time()
    best = load(run_dir, best=True)
    result = evaluate_policy(best, episodes, EVAL_SEED)
    print(f"\n{best_note(best.selection, result.fresh, episodes)} "
          f"({time.time() - start:.0f} s):")
    print(result.table())
    print(f"use it with --best: `paco eval --checkpoint {run_dir} --best`, `paco extend "
          f"--checkpoint {run_dir} --best ...`, or paco.load({str(run_dir)!r}, best=True)")


CPU_SIZED_STEPS = 1_000_000
"""A CPU run longer than this is told what fits a CPU better (quick is 300k)."""


def cost_note(preset: str, cfg: TrainConfig, num_tasks: int) -> str | None:
    """For a long run on a CPU: its size, and what fits a CPU; None for any other run."""
    from paco.train import resolve_device

    if resolve_device(cfg.device).type != "cpu" or cfg.total_steps <= CPU_SIZED_STEPS:
        return None
    a = cfg.agent
    size = (f"{num_tasks} tasks, K = {a.num_groups}, hidden {list(a.hidden)}, batch "
            f"{a.batch_size}, {cfg.total_steps:,} env steps")
    return (f"paco train: preset {preset} ({size}) on the CPU: no GPU is seen. On a CPU this "
            "takes many hours; its projected time follows once updates start.\n"
            "  What fits a CPU: `paco train --preset quick` (about 17 min on 2 cores), or the "
            "shipped bases, with no training: `paco extend --new-task drawer-close-v2`, "
            "`paco analyze --pca`.")


def _run_name(preset: str, cfg: TrainConfig) -> str:
    what = cfg.env.benchmark if not cfg.env.tasks else f"{len(cfg.env.tasks)}tasks"
    if len(cfg.env.tasks) == 1:
        what = cfg.env.tasks[0]
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return f"{preset}-{variant_name(cfg.agent)}-{what}-{cfg.env.goals}-s{cfg.seed}-{stamp}"
