"""What a stage says while it runs: a line per phase, and one per evaluation without a bar."""

from __future__ import annotations

import sys
from typing import Any

from tqdm import tqdm


def phase(bar: tqdm, text: str) -> None:
    """A phase starting or ending: printed above the progress bar, or alone without one."""
    tqdm.write(f"{bar.desc}: {text}" if bar.desc else text, file=sys.stderr)


def evaluation(bar: tqdm, text: str) -> None:
    """An evaluation inside a phase: the bar's postfix, or a line with ``--no-progress``."""
    if bar.disable:
        phase(bar, text)
    else:
        bar.set_postfix_str(text)


def masked_note(stats: dict[str, Any]) -> str:
    """How many of a phase's updates were masked as extreme, when any were."""
    if not stats.get("masked_updates"):
        return ""
    return f"; {stats['masked_updates']} of its {stats['updates']} updates masked as extreme"
