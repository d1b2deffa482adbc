"""Two independent pieces of work side by side: the twin critics' forward and backward passes
run on two threads where a CPU is spare (speed code: the numbers are the same on one
thread)."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import torch

First = TypeVar("First")
Second = TypeVar("Second")
SECOND_THREAD = "auto"
"""``auto``: a second thread where torch runs its ops on one thread and a CPU is spare
(`has_spare_cpu`); ``on``: always (on CPU); ``off``: never. The numbers are the same either
way; only the time differs."""
SPARE_CPU = 0.5
"""How much of a CPU, beyond the one this process works on, the other processes must leave
free for `in_pair` to use a second thread."""
LOAD_MINUTE = 60.0
"""The time constant of Linux's 1-minute load average, with which this process's own CPU
use is averaged too, so that the two can be compared."""
_second_thread: ThreadPoolExecutor | None = None


def _flush_subnormals() -> None:
    """The second thread treats subnormal floats as zero, as paco's threads do
    (`paco.fastpath.flush_subnormals`)."""
    torch.set_flush_denormal(True)


def has_spare_cpu(allowed: int, load: float, own: float) -> bool:
    """Whether a second thread finds a CPU: this process may use two or more, and the other
    processes (the 1-minute ``load`` average less this process's ``own`` average CPU use)
    leave a CPU and a half free. On 2 cores busy with two runs the second thread waited for a
    core, and updates took 5 % longer with it than without it."""
    return allowed >= 2 and load - own <= allowed - 1 - SPARE_CPU


class _Load:
    """`has_spare_cpu` for this process now, looked up at most once a second."""

    def __init__(self) -> None:
        self.wall, self.cpu = time.monotonic(), time.process_time()
        self.own = 0.0  # this process's CPU use, averaged as the load average is
        self.spare = False
        self.checked = -math.inf

    def spare_cpu(self) -> bool:
        now = time.monotonic()
        if now - self.checked < 1.0:
            return self.spare
        cpu = time.process_time()
        if now > self.wall:
            rate = (cpu - self.cpu) / (now - self.wall)
            self.own += (rate - self.own) * (1 - math.exp(-(now - self.wall) / LOAD_MINUTE))
        self.wall, self.cpu, self.checked = now, cpu, now
        self.spare = has_spare_cpu(len(os.sched_getaffinity(0)), os.getloadavg()[0], self.own)
        return self.spare


_load = _Load()


def in_pair(first: Callable[[], First], second: Callable[[], Second],
            device: torch.device) -> tuple[First, Second]:
    """``(first(), second())``, with ``second`` on a second thread while ``first`` runs here,
    where the work is on CPU and `SECOND_THREAD` allows it; else in turn.

    For work in which neither writes what the other reads, such as the twin critics' passes:
    torch's ops release the GIL, so at the quick size the pair takes about three quarters of
    the time the two take in turn. Each result comes from the same ops either way, so the
    numbers do not depend on the thread. Autograd's grad and inference modes belong to a
    thread: the second thread runs under this one's.
    """
    global _second_thread
    # torch already on several threads (paper-size work: paco.fastpath.threads_for) has the
    # CPUs to itself
    wanted = SECOND_THREAD == "on" or (SECOND_THREAD == "auto" and torch.get_num_threads() == 1
                                       and _load.spare_cpu())
    if device.type != "cpu" or not wanted:
        return first(), second()
    if _second_thread is None:
        _second_thread = ThreadPoolExecutor(1, "paco-pair", initializer=_flush_subnormals)
    grad, inference = torch.is_grad_enabled(), torch.is_inference_mode_enabled()

    def under_callers_modes() -> Second:
        with torch.inference_mode(inference), torch.set_grad_enabled(grad):
            return second()

    other = _second_thread.submit(under_callers_modes)
    try:
        here = first()
    finally:
        there = other.result()  # the second never runs on past this call
    return here, there
