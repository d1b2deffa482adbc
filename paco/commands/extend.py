"""``paco extend``: its options and the run that learns new tasks on a checkpoint. The recipe,
its settings and the new tasks' names are checked before torch, Meta-World or the checkpoint
loads."""

from __future__ import annotations

import argparse
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING

from continual.options import (
    DEFAULT_RECIPE,
    RECIPES,
    SEQUENCES,
    SETTINGS,
    ExtendOptions,
    choices,
    option_help,
    parse_sets,
    validate,
    with_recipe,
)
from paco.config import MAX_GROUPS
from paco.counts import count
from paco.errors import PacoError
from paco.task_names import resolve_tasks

if TYPE_CHECKING:
    from continual.report import Curve

FIELD_FLAGS = {"method": str, "search": str, "search_steps": count, "threshold": float,
               "grow_groups": count, "grow_steps": count, "eval_every": count,
               "eval_episodes": count, "seed": count}
"""The `ExtendOptions` fields that are flags of their own (--search-steps ...), and their
parsers; their help is the field's docstring."""


def _epilog() -> str:
    """The recipes, one line each, and the settings --set extend.KEY takes."""
    width = max(map(len, RECIPES))
    recipes = "\n".join(f"  {name:<{width}}  {r.summary}" for name, r in RECIPES.items())
    settings = "\n".join(
        f"  extend.{key}={'|'.join(choices(key)) or 'N'}"
        + "".join(f"\n      {line}" for line in textwrap.wrap(option_help(key), 82))
        for key in SETTINGS)
    return (f"recipes (--recipe NAME; default {DEFAULT_RECIPE}):\n{recipes}\n\n"
            f"settings of a recipe, one by one (--set extend.KEY=VALUE, after --recipe):\n"
            f"{settings}")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.description = (
        "Learn new tasks on top of a trained PaCo checkpoint, one stage per task. Each stage\n"
        "scores the subspace's own points (every old task's w, and their mean), searches for a\n"
        "new w with Φ frozen, and when no point reaches --threshold, adds --grow-groups new\n"
        "parameter groups that only the new task uses. The old tasks keep their groups and w,\n"
        "and the report checks that their actions did not change. The old checkpoint is only\n"
        "read. --recipe picks how search and growth start."
    )
    p.epilog = _epilog()
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--new-task", action="append", metavar="TASK",
                      help="a Meta-World task to learn (repeatable: learned in the given order)")
    what.add_argument("--sequence", choices=sorted(SEQUENCES),
                      help="a named task sequence: cw10 is Continual World's CW10 order; "
                           "cpu5 five tasks that SAC learns within 100k steps on a CPU, for the "
                           "quick base")
    what.add_argument("--resume", type=Path, metavar="OUT",
                      help="continue an interrupted `paco extend` run folder: the tasks its "
                           "report planned and did not finish, with its options (its recipe "
                           "included), from its last finished stage")
    p.add_argument("--checkpoint", type=Path,
                   help="checkpoint file, run folder, or shipped base (transfer, quick); default: your "
                        "newest run under checkpoints/, else the shipped transfer base")
    p.add_argument("--best", action="store_true",
                   help="start from the run folder's best checkpoint (checkpoints/best.ckpt), "
                        "not its newest")
    p.add_argument("--out", type=Path,
                   help="new run folder for the extended checkpoint (default: a new folder "
                        "under checkpoints/); must not exist or be empty")
    p.add_argument("--recipe", metavar="NAME",
                   help=f"how search and growth start, one of the recipes below (default: "
                        f"{DEFAULT_RECIPE})")
    p.add_argument("--set", action="append", default=[], metavar="extend.KEY=VALUE",
                   help="override one setting of the recipe, e.g. --set extend.grow_w=learned "
                        "(repeatable; the settings are listed below; default: none, the recipe's own)")
    for name, parse in FIELD_FLAGS.items():
        allowed = choices(name)
        p.add_argument("--" + name.replace("_", "-"), type=parse, metavar="|".join(allowed) or None,
                       help=option_help(name))
    p.add_argument("--reference", type=Path, action="append", default=[], metavar="RUN_DIR",
                   help="a from-scratch single-task `paco train` run of a new task, for forward "
                        "transfer (repeatable, one per task; default: none, so no forward transfer)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--no-tensorboard", action="store_true",
                   help="write no TensorBoard event files (OUT/tb/: the stages' curves)")


def options_from_args(args: argparse.Namespace) -> ExtendOptions:
    """The options the command line describes: the recipe, its --set overrides, the flags."""
    given = {name: getattr(args, name) for name in FIELD_FLAGS if getattr(args, name) is not None}
    opts = ExtendOptions(**given, progress=not args.no_progress,
                         tensorboard=not args.no_tensorboard)
    return validate(with_recipe(opts, args.recipe or DEFAULT_RECIPE, parse_sets(args.set)))


def run(args: argparse.Namespace) -> int:
    """Check the options and task names, load the checkpoint, learn the tasks, print the report."""
    if args.resume is not None:
        return _resume(args)
    opts = options_from_args(args)
    named_tasks = list(resolve_tasks(args.new_task)) if args.new_task else []  # the -v2 notes print here
    from continual.extend import default_out, extend, load_base, new_task_list
    from continual.report import format_report
    from paco.bases import default_checkpoint, resolve_checkpoint
    from paco.run_folder import DEFAULT_ROOT

    file = resolve_checkpoint(args.checkpoint or default_checkpoint(), best=args.best)
    print(f"checkpoint: {file}", flush=True)
    base = load_base(file)
    if args.sequence:
        tasks = new_task_list(list(SEQUENCES[args.sequence]), base, sequence=args.sequence)
    else:
        tasks = new_task_list(named_tasks, base)
    grows = opts.grow_groups if opts.method == "paco" else 0
    most = base.config.agent.num_groups + grows * len(tasks)
    if most > MAX_GROUPS:
        raise PacoError(f"K could grow from {base.config.agent.num_groups} to {most} over "
                        f"{len(tasks)} stage(s), past the limit of {MAX_GROUPS}; lower "
                        "--grow-groups or add fewer tasks")
    references, runs = _references(args.reference)
    for task, curve in references.items():
        if task not in tasks:
            raise PacoError(f"a --reference run trains {task}, which is not one of the new tasks")
        _check_grid(task, curve, opts)
    out = args.out or default_out(base, tasks, opts.seed, DEFAULT_ROOT)
    print(f"output: {out}", flush=True)
    record = extend(base, tasks, out, opts, references, runs)
    print()
    print(format_report(record))
    return 0


def _resume(args: argparse.Namespace) -> int:
    """``--resume OUT``: the report's options and tasks; any other choice is an error."""
    for flag in ("checkpoint", "out"):
        if getattr(args, flag) is not None:
            raise PacoError(f"--resume continues in OUT from its own checkpoint; leave out --{flag}")
    if args.best:
        raise PacoError("--resume continues from OUT's last finished stage; leave out --best")
    for name in ("recipe", "set", *FIELD_FLAGS):
        if getattr(args, name) not in (None, []):
            raise PacoError(f"--resume keeps the options in {args.resume}/extension.json; leave "
                            f"out --{name.replace('_', '-')}")
    from continual.extend import resume
    from continual.report import format_report

    references, runs = _references(args.reference)
    record = resume(args.resume, references, runs, not args.no_progress, not args.no_tensorboard)
    print()
    print(format_report(record))
    return 0


def _references(runs: list[Path]) -> tuple[dict[str, Curve], dict[str, Path]]:
    """The --reference runs' curves and folders, by task; two runs of one task are refused,
    since a stage's forward transfer is against one reference."""
    from continual.report import reference_curve

    curves, folders = {}, {}
    for run in runs:
        task, curve = reference_curve(run)
        if task in folders:
            raise PacoError(f"--reference {folders[task]} and --reference {run} both train "
                            f"{task}; give one per task (paco analyze --continual --runs "
                            "averages several)")
        curves[task], folders[task] = curve, run
    return curves, folders


def _check_grid(task: str, reference: Curve, opts: ExtendOptions) -> None:
    """Forward transfer takes the reference at the stage's evaluation steps
    (`continual.report.matched_curves`): refuse, before any training, a reference that lacks
    one of them."""
    from continual.report import matched_curves

    planned = [(float(x), 0.0) for x in range(0, opts.budget + 1, opts.eval_every)]
    try:
        matched_curves(planned, reference, opts.budget)
    except ValueError as e:
        raise PacoError(f"the --reference run of {task}: {e} (--eval-every "
                        f"{opts.eval_every})") from None
