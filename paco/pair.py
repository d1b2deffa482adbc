"""Two independent pieces of work side by side: the twin critics' forward and backward passes
run on two threads where the process may use two CPUs (speed code: the numbers are the same
on one CPU)."""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import torch

First = TypeVar("First")
Second = TypeVar("Second")
_second_thread: ThreadPoolExecutor | None = None


def _flush_subnormals() -> None:
    """The second thread treats subnormal floats as zero, as paco's threads do
    (`paco.fastpath.flush_subnormals`)."""
    torch.set_flush_denormal(True)


def in_pair(first: Callable[[], First], second: Callable[[], Second],
            device: torch.device) -> tuple[First, Second]:
    """``(first(), second())``, with ``second`` on a second thread while ``first`` runs here,
    where the work is on CPU and this process may run on more than one CPU; else in turn.

    For work in which neither writes what the other reads, such as the twin critics' passes:
    torch's ops release the GIL, so at the quick size the pair takes about three quarters of
    the time the two take in turn. Each result comes from the same ops either way, so the
    numbers do not depend on the thread. Autograd's grad and inference modes belong to a
    thread: the second thread runs under this one's.
    """
    global _second_thread
    if device.type != "cpu" or len(os.sched_getaffinity(0)) < 2:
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
