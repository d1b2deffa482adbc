"""``paco extend``: the command line. Heavy imports wait until `run`."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from continual.options import (
    GROW_ALPHAS,
    GROW_CRITICS,
    GROW_INITS,
    GROW_WS,
    METHODS,
    SEARCH_STARTS,
    SEARCHES,
    SEQUENCES,
    ExtendOptions,
    validate,
)
from paco.counts import count
from paco.errors import PacoError

if TYPE_CHECKING:
    from continual.report import Curve

_DEFAULTS = ExtendOptions()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.description = (
        "Learn new tasks on top of a trained PaCo checkpoint, one stage per task. Each stage\n"
        "scores the subspace's own points (every old task's w, and their mean), searches for a\n"
        "new w with Φ frozen, and when no point reaches --threshold, adds --grow-groups new\n"
        "parameter groups that only the new task uses. The old tasks keep their groups and w,\n"
        "and the report checks that their actions did not change. The old checkpoint is only\n"
        "read."
    )
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--new-task", action="append", metavar="TASK",
                      help="a Meta-World task to learn (repeatable: learned in the given order)")
    what.add_argument("--sequence", choices=sorted(SEQUENCES),
                      help="a named task sequence: cw10 is Continual World's CW10 order; "
                           "cpu5 five tasks that SAC learns within 100k steps on a CPU, for the "
                           "quick base")
    what.add_argument("--resume", type=Path, metavar="OUT",
                      help="continue an interrupted `paco extend` run folder: the tasks its "
                           "report planned and did not finish, with its options, from its last "
                           "finished stage")
    p.add_argument("--checkpoint", type=Path,
                   help="checkpoint file, run folder, or shipped base (transfer, quick); default: your "
                        "newest run under checkpoints/, else the shipped transfer base")
    p.add_argument("--best", action="store_true",
                   help="start from the run folder's best checkpoint (checkpoints/best.ckpt), "
                        "not its newest")
    p.add_argument("--out", type=Path,
                   help="new run folder for the extended checkpoint (default: a new folder "
                        "under checkpoints/); must not exist or be empty")
    p.add_argument("--search", choices=SEARCHES, default=_DEFAULTS.search,
                   help="subspace search: SAC on w_new only, or CMA-ES over w_new "
                        f"(default: {_DEFAULTS.search})")
    p.add_argument("--search-start", choices=SEARCH_STARTS, default=_DEFAULTS.search_start,
                   help="the gradient search's critic and temperature: fresh (a new critic and "
                        "init_alpha, as from scratch) or candidate (a trainable copy of the "
                        "base's critic, composed at w_new, and the best candidate's temperature) "
                        f"(default: {_DEFAULTS.search_start})")
    p.add_argument("--search-steps", type=count, default=_DEFAULTS.search_steps,
                   help=f"env steps per task for the search (default: {_DEFAULTS.search_steps})")
    p.add_argument("--threshold", type=float, default=_DEFAULTS.threshold,
                   help="success in [0, 1] that counts as solved in the subspace "
                        f"(default: {_DEFAULTS.threshold})")
    p.add_argument("--method", choices=METHODS, default=_DEFAULTS.method,
                   help="paco (search the subspace, grow Φ if needed, the old tasks kept bit "
                        "for bit) or finetune (the baseline: all of Φ and w_new train on each "
                        "new task for the stage's budget, nothing protected) "
                        f"(default: {_DEFAULTS.method})")
    p.add_argument("--grow-groups", type=count, default=_DEFAULTS.grow_groups,
                   help="new groups per layer when the search fails; 0 never grows "
                        f"(default: {_DEFAULTS.grow_groups})")
    p.add_argument("--grow-steps", type=count, default=_DEFAULTS.grow_steps,
                   help=f"SAC env steps after growth (default: {_DEFAULTS.grow_steps})")
    p.add_argument("--grow-init", choices=GROW_INITS, default=_DEFAULTS.grow_init,
                   help="how the actor's new groups start: fresh (drawn as a new network's, as "
                        "from scratch) or best (Φ at the best subspace point) "
                        f"(default: {_DEFAULTS.grow_init})")
    p.add_argument("--grow-alpha", choices=GROW_ALPHAS, default=_DEFAULTS.grow_alpha,
                   help="the new task's temperature after growth: reset (init_alpha) or search "
                        f"(where the search left it) (default: {_DEFAULTS.grow_alpha})")
    p.add_argument("--grow-critic", choices=GROW_CRITICS, default=_DEFAULTS.grow_critic,
                   help="how the critic's new groups start: search (the new task's critic as "
                        "the search trained it), fresh (drawn anew, as from scratch) or shared "
                        "(the base's critic composed at the best subspace point) "
                        f"(default: {_DEFAULTS.grow_critic})")
    p.add_argument("--grow-w", choices=GROW_WS, default=_DEFAULTS.grow_w,
                   help="w_new after growth: one-hot (stays on the new groups, which alone learn, "
                        "as from scratch) or learned (keeps learning and may mix in the frozen "
                        f"old groups) (default: {_DEFAULTS.grow_w})")
    p.add_argument("--search-patience", type=count, default=_DEFAULTS.search_patience,
                   help="a gradient search whose best success (the candidates' included) has "
                        "not risen for this many env steps gives up and leaves its unused steps "
                        "to growth; 0 never gives up "
                        f"(default: {_DEFAULTS.search_patience})")
    p.add_argument("--eval-every", type=count, default=_DEFAULTS.eval_every,
                   help=f"env steps between SAC evaluations (default: {_DEFAULTS.eval_every})")
    p.add_argument("--eval-episodes", type=count,
                   help="episodes per score and per success table (default: the checkpoint's)")
    p.add_argument("--seed", type=count, default=_DEFAULTS.seed, help="seed of the extension")
    p.add_argument("--reference", type=Path, action="append", default=[], metavar="RUN_DIR",
                   help="a from-scratch single-task `paco train` run of a new task, for forward "
                        "transfer (repeatable, one per task)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--no-tensorboard", action="store_true",
                   help="write no TensorBoard event files (OUT/tb/: the stages' curves)")


def run(args: argparse.Namespace) -> int:
    from continual.extend import default_out, extend, load_base, new_task_list
    from continual.report import format_report
    from paco.checkpoint import DEFAULT_ROOT, default_checkpoint, resolve_checkpoint
    from paco.config import MAX_GROUPS

    opts = validate(ExtendOptions(
        method=args.method, search=args.search, search_start=args.search_start,
        search_steps=args.search_steps, threshold=args.threshold,
        grow_groups=args.grow_groups, grow_steps=args.grow_steps, grow_init=args.grow_init,
        grow_alpha=args.grow_alpha, grow_critic=args.grow_critic,
        grow_w=args.grow_w,
        search_patience=args.search_patience,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes, seed=args.seed, progress=not args.no_progress,
        tensorboard=not args.no_tensorboard,
    ))
    if args.resume is not None:
        return _resume(args, opts)
    file = resolve_checkpoint(args.checkpoint or default_checkpoint(), best=args.best)
    print(f"checkpoint: {file}", flush=True)
    base = load_base(file)
    if args.sequence:
        tasks = new_task_list(list(SEQUENCES[args.sequence]), base, sequence=args.sequence)
    else:
        tasks = new_task_list(args.new_task, base)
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


def _resume(args: argparse.Namespace, given: ExtendOptions) -> int:
    """``--resume OUT``: the report's options and tasks; any other choice is an error."""
    from dataclasses import fields

    from continual.extend import resume
    from continual.report import format_report

    for flag in ("checkpoint", "out"):
        if getattr(args, flag) is not None:
            raise PacoError(f"--resume continues in OUT from its own checkpoint; leave out --{flag}")
    if args.best:
        raise PacoError("--resume continues from OUT's last finished stage; leave out --best")
    for f in fields(ExtendOptions):
        if f.name not in ("progress", "tensorboard") and getattr(given, f.name) != getattr(_DEFAULTS, f.name):
            raise PacoError(f"--resume keeps the options in {args.resume}/extension.json; leave "
                            f"out --{f.name.replace('_', '-')}")
    references, runs = _references(args.reference)
    record = resume(args.resume, references, runs, given.progress, given.tensorboard)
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
