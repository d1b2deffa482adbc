"""The ``paco`` command: train, eval, extend, analyze, bench, sweep.

Every subcommand reports bad input as one line on stderr and exits with code 2, before
anything heavy loads where the input can be checked without it.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from paco import __version__
from paco.commands import Parser
from paco.errors import PacoError
from paco.helptext import plain_text
from paco.provenance import source_commit

COMMANDS = {
    "train": ("paco.commands.train", "train PaCo (or a variant) on Meta-World"),
    "eval": ("paco.commands.eval", "evaluate a checkpoint: per-task success table"),
    "extend": ("paco.commands.extend", "learn new tasks inside Φ's subspace, growing Φ when needed"),
    "analyze": ("paco.commands.analyze", "figures and tables from runs, checkpoints and the paper"),
    "bench": ("paco.commands.bench", "benchmarks: PaCo against plain-MLP and per-sample baselines"),
    "sweep": ("paco.commands.sweep", "grids of training runs over seeds and variants, on Ray or serially"),
}
"""Each subcommand's module (`paco.commands`: ``add_arguments(parser)``, ``run(args) -> int``)
and its one-line help."""


def build_parser() -> argparse.ArgumentParser:
    """``paco``'s parser with every subcommand's, as ``paco --help`` and the manual show them."""
    parser = Parser(prog="paco", description=plain_text(__doc__.splitlines()[0]))
    parser.add_argument("--version", action="version", version=f"paco {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for name, (module, help_text) in COMMANDS.items():
        mod = importlib.import_module(module)
        mod.add_arguments(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # the commit as the command starts (cached): edits made while it runs are not what runs
    source_commit()
    try:
        module = importlib.import_module(COMMANDS[args.command][0])
        return int(module.run(args) or 0)
    except PacoError as e:
        print(f"paco {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"paco {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
