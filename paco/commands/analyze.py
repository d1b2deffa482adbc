"""``paco analyze``: pick views, find their inputs, write figures and tables, print the paths.

Parsing stays cheap (no matplotlib, pandas or torch here at import time), because ``paco``
builds every subcommand's parser on each call; a view's module loads once the options are
checked and the view is planned. Every view is one module of ``analysis`` with a
``write(..., out) -> list[Path]``; this module only plans which to run, on what, and where.
A new view is a new module, its flag in `add_arguments` and one branch in `_Planner.plan`.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from paco.counts import count
from paco.errors import PacoError

if TYPE_CHECKING:
    from analysis.loader import Checkpoint
    from continual.report import Curve

PAPER_DIR = Path("paco-paper")
"""Where ``--paper`` alone writes without ``--out`` (the paper's numbers belong to no run)."""

VIEWS = ("pca", "heatmap", "tables", "curves", "continual", "paper", "video")
_NEWEST = "newest"  # --video given without a checkpoint
EPILOG = (
    "inputs:\n"
    "  checkpoint views (--pca, --heatmap, --video) use --checkpoint, default your newest\n"
    "  run under checkpoints/ (else the shipped transfer base), and each run's newest\n"
    "  checkpoint (its best.ckpt with --best);\n"
    "  run views (--tables, --curves) use --runs, default the run folders of those\n"
    "  checkpoints, and read metrics.csv, so --best does not change them.\n"
    "output folders (without --out):\n"
    "  checkpoint views: RUN/analysis/ in the checkpoint's run folder\n"
    "  run views: analysis/ in the folder that holds all the runs (a sweep folder)\n"
    "  --continual: analysis/ beside extension.json\n"
    "  --paper: paper/ in the first of those folders, or ./paco-paper/ when alone\n"
    "  with --out DIR: DIR itself (DIR/<run name> when checkpoints of several runs are\n"
    "  drawn), and DIR/paper/ for --paper\n"
    "statistics:\n"
    "  tables and curve bands use the sample standard deviation over seeds (ddof=1);\n"
    "  the paper's numbers are shown as published, in percent.\n"
    "examples:\n"
    "  paco analyze --pca --heatmap --checkpoint checkpoints/RUN\n"
    "  paco analyze --tables --curves --runs checkpoints/sweep --at-steps 1e6,2e6\n"
    "  paco analyze --paper\n"
    "  paco analyze --all --runs checkpoints/sweep --out report/"
)
"""The end of ``paco analyze --help``: inputs, output folders, statistics, examples."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``paco analyze``."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = (
        "Figures and tables from training runs, checkpoints, `paco extend` reports and the\n"
        "paper's own numbers. Headless (matplotlib Agg): figures are written as PNG and PDF,\n"
        "tables as Markdown, LaTeX and CSV, and every path written is printed."
    )
    parser.epilog = EPILOG
    _add_views(parser.add_argument_group("views"))
    _add_inputs(parser.add_argument_group("inputs and outputs"))
    _add_options(parser.add_argument_group("options"))


def _add_views(views: argparse._ArgumentGroup) -> None:
    """One flag per view, and --report, --check, --all."""
    views.add_argument("--pca", action="store_true",
                       help="2-D PCA of the tasks' compositional vectors (Figure 8); needs 3+ "
                            "tasks; after paco extend, its new tasks are marked apart from the "
                            "base's, and if it grew Φ the composed parameters are drawn too")
    views.add_argument("--heatmap", action="store_true",
                       help="the compositional matrix W with its values (Figures 6 and 7)")
    views.add_argument("--tables", action="store_true",
                       help="success mean ± std over seeds per method, beside the paper's (Table 6)")
    views.add_argument("--curves", action="store_true",
                       help="mean success against env steps with a ± std band (Figure 5), "
                            "and per task for up to 10 tasks")
    views.add_argument("--continual", type=Path, nargs="+", metavar="PATH",
                       help="forgetting matrix, K over the stages, the new tasks' curves and "
                            "Continual World's metrics, from a `paco extend` report: "
                            "extension.json, or the folder or checkpoint beside it; one-task "
                            "runs in --runs are drawn beside the stages of their task, as "
                            "from-scratch references (several of a task: their mean); two or "
                            "more reports (e.g. --method paco and finetune) are also drawn side "
                            "by side in --out (default: not drawn; --all draws the reports "
                            "beside the checkpoints)")
    views.add_argument("--paper", action="store_true",
                       help="the paper's Figures 7, 8(b), Table 6 as points, Tables 4-8 as "
                            "Markdown and LaTeX, from its published numbers")
    views.add_argument("--video", nargs="?", const=_NEWEST, metavar="CHECKPOINT",
                       help="one evaluation episode per task as MP4 or GIF (default checkpoint: "
                            "as for --checkpoint)")
    views.add_argument("--report", nargs="?", const="", metavar="PAGE",
                       help="rebuild the generated blocks of PAGE (default: results/README.md) "
                            "from the committed records, in place; with --check, only compare "
                            "them")
    views.add_argument("--check", action="store_true",
                       help="with --report: exit 2, naming each block that differs from its "
                            "records, else 0; writes nothing")
    views.add_argument("--all", action="store_true",
                       help="every view its inputs allow; the others are skipped with a note")


def _add_inputs(inputs: argparse._ArgumentGroup) -> None:
    """Where the views read from and write to."""
    inputs.add_argument("--checkpoint", type=Path, action="append", default=[], metavar="PATH",
                        help="checkpoint file, run folder (its newest checkpoint) or shipped base "
                             "(transfer, quick); repeatable (default: your newest run under "
                             "checkpoints/, else the shipped transfer base)")
    inputs.add_argument("--best", action="store_true",
                        help="checkpoint views draw each run folder's best checkpoint "
                             "(checkpoints/best.ckpt), not its newest")
    inputs.add_argument("--runs", type=Path, nargs="+", action="extend", default=[], metavar="DIR",
                        help="run folders, or folders holding run folders (a sweep) (default: "
                             "the run folders of the checkpoints)")
    inputs.add_argument("--out", type=Path, metavar="DIR",
                        help="write everything here (default: each view's folder, listed under "
                             "'output folders' below)")


def _add_options(options: argparse._ArgumentGroup) -> None:
    """The settings of one view or another (--at-steps, the video's)."""
    options.add_argument("--at-steps", metavar="LIST",
                         help="also tabulate at these total env steps, e.g. 1e6,2e6: each run's "
                              "nearest evaluation, if within eval_every/2 (default: none; the "
                              "final and best evaluations only)")
    options.add_argument("--video-format", choices=["auto", "mp4", "gif"], default="auto",
                         help="auto: MP4 if imageio-ffmpeg is installed, else GIF (default: auto)")
    options.add_argument("--video-size", type=count, default=320, metavar="PX",
                         help="frame width and height, 64-480 (default: 320)")
    options.add_argument("--video-tasks", metavar="LIST",
                         help="render only these tasks, e.g. reach,push (default: every task)")
    options.add_argument("--video-seed", type=count, default=12345, metavar="N",
                         help="reset seed of the rendered episodes (default: 12345)")


@dataclass
class _Job:
    """One view on one input: ``write(out)`` writes its files and returns their paths."""

    out: Path
    write: Callable[[Path], list[Path]]


def _requested(args: argparse.Namespace) -> set[str]:
    flags = {
        "pca": args.pca, "heatmap": args.heatmap, "tables": args.tables, "curves": args.curves,
        "continual": args.continual is not None, "paper": args.paper,
        "video": args.video is not None,
    }
    return {view for view, on in flags.items() if on}


def run(args: argparse.Namespace) -> int:
    """Plan every requested view, check its inputs, then write it and print the paths."""
    if args.report is not None:
        from analysis import report

        return report.run(Path(args.report) if args.report else None, check=args.check)
    if args.check:
        raise PacoError("--check applies to --report")
    explicit = _requested(args)
    wanted = set(VIEWS) if args.all else explicit
    if not wanted:
        raise PacoError("choose a view: --pca, --heatmap, --tables, --curves, --continual PATH, "
                        "--paper, --video or --all")
    if args.at_steps is not None and "tables" not in wanted:
        raise PacoError("--at-steps applies to --tables")
    if args.video_tasks is not None and "video" not in wanted:
        raise PacoError("--video-tasks applies to --video")
    if args.best and not wanted & {"pca", "heatmap", "video"}:
        raise PacoError("--best applies to the checkpoint views --pca, --heatmap and --video; "
                        "--tables and --curves read metrics.csv")
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise PacoError(f"--out {args.out} is a file, not a folder")
    planner = _Planner(args, explicit)
    jobs = planner.plan(wanted)
    for job in jobs:
        try:
            paths = job.write(job.out)
        except OSError as e:  # e.g. a file where an output folder should go, or a full disk
            raise PacoError(f"cannot write to {e.filename or job.out}: {e.strerror}") from None
        for path in paths:
            print(path, flush=True)
    return 0


class _Planner:
    """Turns the requested views into jobs. A view that cannot run is an error when asked for
    by name, and a note on stderr when only ``--all`` asked for it."""

    def __init__(self, args: argparse.Namespace, explicit: set[str]) -> None:
        self.args = args
        self.explicit = explicit

    def skip(self, view: str, reason: str) -> None:
        if view in self.explicit:
            raise PacoError(reason)
        print(f"note: skipping --{view}: {reason}", file=sys.stderr)

    def plan(self, wanted: set[str]) -> list[_Job]:
        jobs: list[_Job] = []
        if wanted & {"pca", "heatmap"}:
            jobs += self.composition_jobs(wanted)
        if wanted & {"tables", "curves"}:
            jobs += self.run_jobs(wanted)
        if "continual" in wanted:
            jobs += self.continual_jobs()
        if "paper" in wanted:  # beside the other views' files, or on its own in ./paco-paper
            from analysis import paper

            out = self.args.out or (jobs[0].out if jobs else None)
            jobs.append(_Job(out / "paper" if out else PAPER_DIR, paper.write))
        if "video" in wanted:  # last: the slowest
            jobs += self.video_jobs()
        return jobs

    @functools.cached_property
    def _checkpoints(self) -> list[Checkpoint] | PacoError:
        from analysis.loader import load_checkpoints

        try:
            return load_checkpoints(self.args.checkpoint, best=self.args.best)
        except PacoError as e:
            if self.args.checkpoint:
                raise
            return e

    def checkpoints(self, views: set[str]) -> list[Checkpoint]:
        """--checkpoint's checkpoints, or the newest run's. With none, each of ``views`` is
        skipped: an error for a view named on the command line, a note under --all."""
        loaded = self._checkpoints
        if isinstance(loaded, PacoError):
            for view in sorted(views):
                self.skip(view, str(loaded))
            return []
        return loaded

    def checkpoint_out(self, ck: Checkpoint, checkpoints: list[Checkpoint]) -> Path:
        """Where one checkpoint's figures go: its run's ``analysis/``, or under ``--out`` one
        folder per run, named after the run (after its path below the runs' common folder when
        two runs share a name, so that no run's figures overwrite another's)."""
        if self.args.out is None:
            return ck.run_dir / "analysis"
        run_dirs = list(dict.fromkeys(c.run_dir.resolve() for c in checkpoints))
        if len(run_dirs) == 1:
            return self.args.out
        own = ck.run_dir.resolve()
        if sum(d.name == own.name for d in run_dirs) == 1:
            return self.args.out / own.name
        return self.args.out / own.relative_to(os.path.commonpath(run_dirs))

    def composition_jobs(self, wanted: set[str]) -> list[_Job]:
        from analysis import heatmap, pca

        jobs = []
        checkpoints = self.checkpoints(wanted & {"heatmap", "pca"})
        for ck in checkpoints:
            out = self.checkpoint_out(ck, checkpoints)
            for view, module in (("heatmap", heatmap), ("pca", pca)):
                if view not in wanted:
                    continue
                reason = heatmap.problem(ck.variant)
                if view == "pca":
                    reason = reason or pca.problem(ck.tasks, ck.composition)
                if reason:
                    self.skip(view, f"{reason} ({ck.path})")
                else:
                    jobs.append(_Job(out, functools.partial(module.write, ck)))
        return jobs

    def video_jobs(self) -> list[_Job]:
        from analysis import video
        from analysis.loader import load_checkpoints

        reason = video.problem()
        if reason:
            self.skip("video", reason)
            return []
        if self.args.video in (None, _NEWEST):
            targets = self.checkpoints({"video"})
        else:
            targets = load_checkpoints([Path(self.args.video)], best=self.args.best)
        a = self.args
        fmt, size = video.video_format(a.video_format), video.check_size(a.video_size)
        return [_Job(self.checkpoint_out(ck, targets), functools.partial(
                    video.write, ck, tasks=video.select_tasks(ck, a.video_tasks), fmt=fmt,
                    size=size, seed=a.video_seed))
                for ck in targets]

    def run_jobs(self, wanted: set[str]) -> list[_Job]:
        from analysis import curves, tables
        from analysis.loader import find_runs, group_runs, load_run

        at_steps = tables.parse_steps(self.args.at_steps)
        if self.args.runs:
            runs = find_runs(self.args.runs)
        else:  # the run folders of the checkpoints
            try:
                loaded = self._checkpoints
                if isinstance(loaded, PacoError):
                    raise loaded
                runs = [load_run(f) for f in dict.fromkeys(c.run_dir for c in loaded)]
            except PacoError as e:
                for view in sorted(wanted & {"tables", "curves"}):
                    self.skip(view, f"{e} (or pass --runs DIR)")
                return []
        settings = group_runs(runs)
        if len(settings) > 1:
            print(f"note: the runs cover {len(settings)} settings ("
                  + "; ".join(s.label for s in settings) + "); writing one table per setting "
                  "and one curve figure per setting", file=sys.stderr)
        out = self.args.out or Path(os.path.commonpath([r.path.resolve() for r in runs])) / "analysis"
        jobs = []
        if "tables" in wanted:
            jobs.append(_Job(out, functools.partial(tables.write, runs, at_steps=at_steps)))
        if "curves" in wanted:
            jobs.append(_Job(out, functools.partial(curves.write, runs)))
        return jobs

    def continual_jobs(self) -> list[_Job]:
        from analysis import continual
        from analysis.loader import find_extension, load_extension
        from paco.run_folder import EXTENSION_FILE

        if self.args.continual is not None:
            sources = [find_extension(path) for path in self.args.continual]
        else:  # under --all: reports beside the checkpoints, if any
            sources = [ck.run_dir / EXTENSION_FILE for ck in self.checkpoints({"continual"})
                       if (ck.run_dir / EXTENSION_FILE).exists()]
            if not sources:
                self.skip("continual", f"no {EXTENSION_FILE} in the checkpoints' run folders "
                                       "(pass --continual PATH)")
                return []
        exts = [load_extension(source) for source in dict.fromkeys(sources)]
        if len(exts) > 1 and self.args.out is None:
            raise PacoError(f"--continual: {len(exts)} reports are compared side by side in "
                            "--out DIR; give one")
        if len({e.name for e in exts}) < len(exts):
            raise PacoError("--continual: the reports' run folders must have different names "
                            "(they name the reports' outputs)")
        references = self.references()
        jobs = []
        for ext in exts:
            out = ext.path.parent / "analysis" if self.args.out is None else (
                self.args.out / ext.name if len(exts) > 1 else self.args.out)
            jobs.append(_Job(out, functools.partial(continual.write, ext, references=references)))
        if len(exts) > 1:
            jobs.append(_Job(self.args.out, functools.partial(continual.compare, exts,
                                                              references=references)))
        return jobs

    def references(self) -> dict[str, Curve]:
        """The from-scratch curves among ``--runs``: each one-task run folder's success
        against its env steps, by task (drawn beside an extension stage of that task)."""
        from analysis.loader import find_runs
        from continual.report import mean_curve, reference_curve

        if not self.args.runs:
            return {}
        curves: dict[str, list[Curve]] = {}
        for run in find_runs(self.args.runs):
            if len(run.tasks) == 1:
                task, curve = reference_curve(run.path)
                curves.setdefault(task, []).append(curve)
        for task, found in curves.items():
            if len(found) > 1:
                print(f"note: {task}: the mean of {len(found)} from-scratch runs is its reference",
                      file=sys.stderr)
        return {task: mean_curve(found) for task, found in curves.items()}
