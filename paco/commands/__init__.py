"""The ``paco`` subcommands, one module each: its options (``add_arguments(parser)``, which
imports nothing heavy) and ``run(args) -> int``, which checks the arguments before it loads
torch, Meta-World, matplotlib or a checkpoint. `paco.cli` builds the parsers and dispatches.
"""

from __future__ import annotations

import argparse


class Parser(argparse.ArgumentParser):
    """The parser of ``paco`` and of each subcommand: a bad argument is one line, exit code 2."""

    def error(self, message: str) -> None:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")
