"""One sweep trial: ``paco train ARGS``, which also stops when the process that started it dies.

Run as ``python -m paco.sweep.trial TRAIN_ARGS``. On Linux the kernel sends the trial SIGTERM
when its parent (the sweep, or the Ray worker) goes away, so it checkpoints and exits instead
of running on unwatched next to its own retry.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

from paco.cli import main as cli_main
from paco.sweep.runner import PARENT_ENV

PR_SET_PDEATHSIG = 1


def _stop_with_parent() -> None:
    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        return
    parent = os.environ.get(PARENT_ENV)
    if parent and os.getppid() != int(parent):  # it died before prctl took effect
        sys.exit(128 + signal.SIGTERM)


def main(argv: list[str]) -> int:
    _stop_with_parent()
    return cli_main(["train", *argv])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
