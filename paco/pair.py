"""Two independent pieces of work side by side: the twin critics' forward and backward passes
on two threads, where that is faster (speed code: the numbers are the same on one thread)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import torch

First = TypeVar("First")
Second = TypeVar("Second")
SECOND_THREAD = "auto"
"""``auto``: a second thread where torch runs its ops on one thread, this process may use a
second CPU, and timing says it is faster (`PairTimer`); ``on``: always (on CPU); ``off``:
never. The numbers are the same either way; only the time differs."""
BLOCK = 64
"""Calls timed together: 16 quick-size updates, the same mix of passes in each block."""
TRIAL_EVERY = 32
"""Blocks between two trials of the way not taken, so that a change in the machine's load
is followed within a few seconds at the quick size."""
_second_thread: ThreadPoolExecutor | None = None


class PairTimer:
    """Chooses, by timing, whether `in_pair` uses its second thread.

    Blocks of `BLOCK` calls run one way or the other: two blocks each way first (alternated),
    then the faster way, with one block the other way every `TRIAL_EVERY` blocks; a trial
    faster than the last block the chosen way switches. On 2 idle cores the second thread made
    quick-size updates about 1.1x faster; on 2 cores busy with two runs it made them 5 %
    slower, and a load average cannot tell these apart at a run's start.
    """

    def __init__(self) -> None:
        self.seconds = {True: float("inf"), False: float("inf")}  # last block's time per way
        self.block = 0
        self.calls = 0
        self.spent = 0.0
        self.choice = True

    def threaded(self) -> bool:
        """The way the next call goes."""
        if self.block < 4:
            return self.block % 2 == 0
        if self.block % TRIAL_EVERY == TRIAL_EVERY - 1:
            return not self.choice
        return self.choice

    def record(self, threaded: bool, seconds: float) -> None:
        """One call's time; at a block's end, what it says."""
        self.spent += seconds
        self.calls += 1
        if self.calls < BLOCK:
            return
        self.seconds[threaded] = self.spent
        self.calls, self.spent = 0, 0.0
        self.block += 1
        self.choice = self.seconds[True] < self.seconds[False]


_timer = PairTimer()


def _flush_subnormals() -> None:
    """The second thread treats subnormal floats as zero, as paco's threads do
    (`paco.fastpath.flush_subnormals`)."""
    torch.set_flush_denormal(True)


def _run_in_turn(first: Callable[[], First], second: Callable[[], Second]) -> tuple[First, Second]:
    return first(), second()


def _run_side_by_side(first: Callable[[], First],
                      second: Callable[[], Second]) -> tuple[First, Second]:
    global _second_thread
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


def in_pair(first: Callable[[], First], second: Callable[[], Second],
            device: torch.device) -> tuple[First, Second]:
    """``(first(), second())``, with ``second`` on a second thread while ``first`` runs here
    where `SECOND_THREAD` allows it; else in turn.

    For work in which neither writes what the other reads, such as the twin critics' passes:
    torch's ops release the GIL. Each result comes from the same ops either way, so the
    numbers do not depend on the thread. Autograd's grad and inference modes belong to a
    thread: the second thread runs under this one's.
    """
    if device.type != "cpu" or SECOND_THREAD == "off":
        return _run_in_turn(first, second)
    if SECOND_THREAD == "on":
        return _run_side_by_side(first, second)
    # torch already on several threads (paper-size work: paco.fastpath.threads_for), or one
    # CPU: the CPUs are taken
    if torch.get_num_threads() > 1 or len(os.sched_getaffinity(0)) < 2:
        return _run_in_turn(first, second)
    threaded = _timer.threaded()
    start = time.perf_counter()
    result = (_run_side_by_side if threaded else _run_in_turn)(first, second)
    _timer.record(threaded, time.perf_counter() - start)
    return result
