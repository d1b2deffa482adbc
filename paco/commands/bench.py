"""``paco bench``: its options and the run over the chosen cases (`paco.bench`). The options are
checked before torch loads."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from paco.counts import count
from paco.errors import PacoError

CASES = ("layer", "update", "collect", "train", "trained")
"""The cases, in the order they run (`paco.bench.CASES`; tests/test_commands.py compares them)."""
SIZES = ("paper", "quick", "tiny")
"""The sizes (the keys of `paco.bench.SIZES`)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``paco bench`` flags."""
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
    parser.add_argument("--vector-strategy", choices=["sync", "async", "worker"],
                        help="collect and train: how the envs step (env.vector_strategy; "
                             "default: the preset's)")
    parser.add_argument("--no-tensorboard", action="store_true",
                        help="train: run without the TensorBoard training curves")


def run(args: argparse.Namespace) -> int:
    """Check the options, run the chosen cases and print their table (or JSON)."""
    if args.repeats is None:
        args.repeats = 3 if args.size == "tiny" else 10
    if args.repeats < 1 or args.warmup < 0:
        raise PacoError("--repeats must be >= 1 and --warmup >= 0")
    if args.threads is not None and args.threads < 1:
        raise PacoError("--threads must be >= 1")
    import torch

    from paco.bench import format_table, run_cases
    from paco.train import resolve_device

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    if args.cuda_graph and device.type != "cuda":
        raise PacoError("--cuda-graph needs a CUDA device (--device cuda)")
    results = run_cases(args, device)
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print(format_table(results))
    return 0
