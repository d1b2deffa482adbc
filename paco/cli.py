"""The ``paco`` command: train, eval, extend, analyze, bench, sweep.

Every subcommand reports bad input as one line on stderr and exits with code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from paco.errors import PacoError
from paco.helptext import plain_text
from paco.provenance import source_commit

# Each subcommand lives in its own module, which defines add_arguments(parser) (cheap, no
# heavy imports) and run(args) -> int.
COMMANDS = {
    "train": ("paco.train_command", "train PaCo (or a variant) on Meta-World"),
    "eval": ("paco.eval_command", "evaluate a checkpoint: per-task success table"),
    "extend": ("continual.cli", "learn new tasks inside Φ's subspace, growing Φ when needed"),
    "analyze": ("analysis.cli", "figures and tables from runs, checkpoints and the paper"),
    "bench": ("paco.bench", "benchmarks: PaCo against plain-MLP and per-sample baselines"),
    "sweep": ("paco.sweep", "grids of training runs over seeds and variants, on Ray or serially"),
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="paco", description=plain_text(__doc__.splitlines()[0]))
    parser.add_argument("--version", action="version", version=f"paco {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, (module, help_text) in COMMANDS.items():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name != module:
                raise
            continue
        if hasattr(mod, "add_arguments"):
            mod.add_arguments(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def _version() -> str:
    from paco import __version__

    return __version__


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
