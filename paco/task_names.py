"""Meta-World 3's task names, their ``-v2`` aliases and the benchmarks' task lists, without
importing Meta-World: a command checks the tasks it is given before anything heavy loads.

`ALL_TASKS` and `BENCHMARKS` are Meta-World 3's own lists, in its order (tests/test_commands.py
compares them with ``metaworld.env_dict``).
"""

from __future__ import annotations

import difflib
import sys
from collections.abc import Sequence

from paco.config import EnvConfig
from paco.errors import PacoError

ALL_TASKS: tuple[str, ...] = (
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3", "button-press-topdown-v3",
    "button-press-topdown-wall-v3", "button-press-v3", "button-press-wall-v3", "coffee-button-v3",
    "coffee-pull-v3", "coffee-push-v3", "dial-turn-v3", "disassemble-v3", "door-close-v3",
    "door-lock-v3", "door-open-v3", "door-unlock-v3", "hand-insert-v3", "drawer-close-v3",
    "drawer-open-v3", "faucet-open-v3", "faucet-close-v3", "hammer-v3", "handle-press-side-v3",
    "handle-press-v3", "handle-pull-side-v3", "handle-pull-v3", "lever-pull-v3",
    "pick-place-wall-v3", "pick-out-of-hole-v3", "pick-place-v3", "plate-slide-v3",
    "plate-slide-side-v3", "plate-slide-back-v3", "plate-slide-back-side-v3",
    "peg-insert-side-v3", "peg-unplug-side-v3", "soccer-v3", "stick-push-v3", "stick-pull-v3",
    "push-v3", "push-wall-v3", "push-back-v3", "reach-v3", "reach-wall-v3", "shelf-place-v3",
    "sweep-into-v3", "sweep-v3", "window-open-v3", "window-close-v3",
)
"""Every Meta-World 3 task (``metaworld.env_dict.ALL_V3_ENVIRONMENTS``)."""
BENCHMARKS: dict[str, tuple[str, ...]] = {
    "mt10": ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3",
             "drawer-close-v3", "button-press-topdown-v3", "peg-insert-side-v3",
             "window-open-v3", "window-close-v3"),
    "mt50": ALL_TASKS,
}
"""The tasks of MT10 and MT50 (``env_dict.MT10_V3``, ``env_dict.MT50_V3``)."""


def resolve_task(name: str, notify: bool = True) -> str:
    """The Meta-World 3 name of a task; a paper ``-v2`` name maps to ``-v3`` with a notice."""
    name = name.strip()
    if name in ALL_TASKS:
        return name
    if name.endswith("-v2") and name[:-3] + "-v3" in ALL_TASKS:
        new = name[:-3] + "-v3"
        if notify:
            print(f"note: {name} is the paper's Meta-World V2 name; using {new}", file=sys.stderr)
        return new
    close = difflib.get_close_matches(name.replace("-v2", "-v3"), ALL_TASKS, n=1, cutoff=0.5)
    hint = f"; did you mean {close[0]}?" if close else "; see metaworld's task list"
    raise PacoError(f"unknown task {name!r}{hint}")


def resolve_tasks(names: Sequence[str]) -> tuple[str, ...]:
    tasks = tuple(resolve_task(n) for n in names)
    duplicates = sorted({t for t in tasks if tasks.count(t) > 1})
    if duplicates:
        raise PacoError(f"task listed twice: {', '.join(duplicates)}")
    return tasks


def task_list(env: EnvConfig) -> tuple[str, ...]:
    """The run's tasks: ``env.tasks`` if given, else the benchmark's."""
    if env.tasks:
        return resolve_tasks(env.tasks)
    return BENCHMARKS[env.benchmark]


def short_name(task: str) -> str:
    """``drawer-open-v3`` -> ``drawer-open``, for plots and tables."""
    return task.rsplit("-v", 1)[0]
