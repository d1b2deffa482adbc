"""``paco sweep``: grids of ``paco train`` runs over seeds and variants, on Ray or serially.

A sweep folder holds one run folder per trial, a ``<trial>.log`` per trial, and ``sweep.json``,
the index of the grid and of every trial's state. ``paco sweep --resume DIR`` continues it.
The grid and its runners are `paco.sweep`'s; the options are checked before they load.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import TYPE_CHECKING

from paco.commands import Parser
from paco.commands.train import add_train_options
from paco.counts import count
from paco.errors import PacoError
from paco.sweep.grid import RECIPES

if TYPE_CHECKING:
    from paco.sweep.runner import RayRunner, SerialRunner

# paco train options that a sweep sets per trial itself, so it does not pass them through.
PER_TRIAL = {"variant", "seed", "run_dir", "resume", "overwrite", "no_progress"}


def train_parser() -> argparse.ArgumentParser:
    """The ``paco train`` parser, built by `paco.commands.train`'s own definition."""
    parser = Parser(prog="paco train")
    add_train_options(parser)
    return parser


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the sweep's own options, then every ``paco train`` option, to ``parser``."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        "recipes (the paper's protocol for one table or figure; --seeds and --variant narrow "
        "them):\n" + "\n".join(
            f"  {r.name:<8} {r.benchmark}-{'rand' if r.goals == 'random' else 'fixed'}, "
            f"{', '.join(r.variants)}, seeds {r.seeds[0]}-{r.seeds[-1]}, "
            f"{r.total_steps // 1_000_000}M steps, K={r.num_groups}  (paco analyze {r.view})"
            for r in RECIPES.values()
        ) + "\n\npresets and config keys for --preset, --config and --set: paco train --help"
        "\n\nexamples:\n"
        "  paco sweep --seeds 0-9 --variant paco,maskout,vanilla --benchmark mt10\n"
        "  paco sweep --recipe figure5 --scale 0.01 --seeds 0-2\n"
        "  paco sweep --resume checkpoints/sweep-figure5-20250101-120000"
    )
    g = parser.add_argument_group("the grid")
    g.add_argument("--recipe", choices=list(RECIPES),
                   help="the paper's benchmark, variants, seeds, steps and eval points for one "
                        "table or figure, listed below (default: none; the grid is --seeds by "
                        "--variant over the paco train options)")
    g.add_argument("--scale", type=float,
                   help="multiply a recipe's steps and eval points by this, in (0, 1], e.g. "
                        "0.01 on a laptop (default: 1, the recipe's full size)")
    g.add_argument("--seeds", help="seeds: ranges and lists, e.g. 0-9 or 0,3,5-7 (default: the "
                                   "recipe's, else the config's seed)")
    g.add_argument("--variant", help="comma-separated variants, e.g. paco,maskout,vanilla "
                                     "(default: the recipe's, else the config's)")
    g.add_argument("--out", type=Path, metavar="DIR",
                   help="the sweep folder (default: a new one under checkpoints/)")
    g.add_argument("--resume", type=Path, metavar="SWEEP_DIR",
                   help="continue a sweep: finished trials are kept, the others resume "
                        "(default: start a new sweep)")
    e = parser.add_argument_group("where trials run")
    e.add_argument("--address", help="join a Ray cluster: auto, HOST:PORT or ray://HOST:PORT "
                                     "(default: start a local Ray on this machine's cores)")
    e.add_argument("--local-serial", action="store_true",
                   help="run the trials one by one in this process, without Ray")
    e.add_argument("--cpus-per-trial", type=float, default=1.0, metavar="N",
                   help="CPUs each trial reserves (default: 1)")
    e.add_argument("--gpus-per-trial", type=float, default=0.0, metavar="N",
                   help="GPUs each trial reserves, may be a fraction (default: 0)")
    e.add_argument("--max-retries", type=count, default=2, metavar="N",
                   help="times a failed or preempted trial is resumed from its checkpoint "
                        "(default: 2)")
    e.add_argument("--no-progress", action="store_true", help="hide the overall progress bar")
    t = parser.add_argument_group("paco train options, passed to every trial")
    parser.set_defaults(train_actions=add_train_options(t, skip=PER_TRIAL))


def train_argv(args: argparse.Namespace) -> list[str]:
    """The ``paco train`` options given on a sweep's command line, as arguments again."""
    out: list[str] = []
    for action in args.train_actions:
        value = getattr(args, action.dest)
        if value is None or value == action.default:
            continue
        flag = action.option_strings[-1]
        if action.nargs == 0:
            out.append(flag)
            continue
        for item in value if isinstance(value, list) else [value]:
            out += [flag, str(item.resolve() if isinstance(item, Path) else item)]
    return out


def run(args: argparse.Namespace) -> int:
    """Build or reload the sweep, run its unfinished trials, print the summary."""
    _check_options(args)
    from paco.sweep.driver import Sweep, drive, new_sweep, summary

    if args.resume:
        sweep = Sweep.load(args.resume)
    else:
        given = train_argv(args)
        out = args.out or Path("checkpoints") / (
            f"sweep-{args.recipe or args.preset or 'paper'}-{time.strftime('%Y%m%d-%H%M%S')}")
        if args.wandb and args.wandb_group is None:  # one W&B group per sweep
            given += ["--wandb-group", out.resolve().name]
        sweep = new_sweep(out, given, args.recipe, args.scale, args.variant, args.seeds,
                          train_parser())
    if all(t.state == "done" for t in sweep.trials):
        summary(sweep, 0.0)
        return 0
    runner = _runner(args)
    try:
        sweep.open(runner_info={
            "mode": "serial" if args.local_serial else f"ray:{args.address or 'local'}",
            "cpus_per_trial": args.cpus_per_trial,
            "gpus_per_trial": args.gpus_per_trial,
            "max_retries": args.max_retries,
        })
    except BaseException:
        runner.close()
        raise
    return drive(sweep, runner, args.max_retries, progress=not args.no_progress)


def _check_options(args: argparse.Namespace) -> None:
    """Reject option values and combinations that cannot work, before anything starts."""
    if args.cpus_per_trial <= 0:
        raise PacoError("--cpus-per-trial must be > 0")
    if args.gpus_per_trial < 0:
        raise PacoError("--gpus-per-trial must be >= 0")
    if args.max_retries < 0:
        raise PacoError("--max-retries must be >= 0")
    if args.local_serial and args.address:
        raise PacoError("--address joins a Ray cluster; it cannot go with --local-serial")
    if args.wandb:
        from paco.logger import check_wandb

        check_wandb()
    if args.scale is not None and not args.recipe and not args.resume:
        raise PacoError("--scale shrinks a --recipe; without one, set --steps and --eval-every")
    if args.resume:
        extra = [f"--{k.replace('_', '-')}" for k in ("recipe", "scale", "seeds", "variant", "out")
                 if getattr(args, k) is not None] + train_argv(args)[:1]
        if extra:
            raise PacoError(f"--resume continues the grid recorded in sweep.json; drop {extra[0]}")


def _runner(args: argparse.Namespace) -> SerialRunner | RayRunner:
    """Ray (local or a cluster) unless --local-serial; a missing Ray is a one-line error."""
    from paco.sweep.runner import RayRunner, SerialRunner

    if args.local_serial:
        return SerialRunner(threads=max(1, int(args.cpus_per_trial)))
    return RayRunner(args.address, args.cpus_per_trial, args.gpus_per_trial)
