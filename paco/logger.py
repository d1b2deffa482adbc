"""Training curves: one logger in front of TensorBoard event files and a Weights & Biases run.

`paco train` and `paco extend` call one `RunLogger` (``scalars``, ``image``, ``histogram``,
``flush``, ``close``), whatever it writes to. TensorBoard's writer (``RUN/tb/``) queues events
for a thread of its own, so logging never waits for the disk; W&B is optional (``pip install
-e '.[wandb]'``) and works offline (``WANDB_MODE=offline``, then ``wandb sync``). A sink that
fails to write, as on a full disk, is warned about once and turned off, and the run trains
on: its checkpoints and ``metrics.csv`` do not depend on it.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import secrets
import sys
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from tqdm import tqdm

from paco.config import LogConfig
from paco.errors import PacoError

TB_DIR = "tb"
"""Where in a run folder the TensorBoard event files go."""
WANDB_MISSING = ("--wandb needs the wandb package: pip install -e '.[wandb]' in the paco checkout "
                 "(or pip install wandb)")
TB_QUEUE = 1000
"""Events the TensorBoard writer may hold before a log call waits for its thread."""


def check_wandb() -> None:
    """A one-line error, saying how to install it, when W&B is asked for but not installed."""
    if importlib.util.find_spec("wandb") is None:
        raise PacoError(WANDB_MISSING)


def new_wandb_id() -> str:
    """An id for a new W&B run; a run folder keeps it in config.json so a resume continues it."""
    return secrets.token_hex(6)


class _Sink(Protocol):
    """What a `RunLogger` writes to (TensorBoard, W&B); ``where`` names it in a warning."""

    where: str

    def scalars(self, step: int, values: Mapping[str, float]) -> None: ...
    def image(self, tag: str, step: int, pixels: np.ndarray) -> None: ...
    def histogram(self, tag: str, step: int, values: np.ndarray) -> None: ...
    def flush(self) -> None: ...
    def close(self) -> None: ...


class RunLogger:
    """The one object a loop logs through; with no sinks every call does nothing."""

    def __init__(self, sinks: list[_Sink]) -> None:
        self.sinks = sinks

    @property
    def enabled(self) -> bool:
        return bool(self.sinks)

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        self._each(lambda sink: sink.scalars(step, values))

    def image(self, tag: str, step: int, pixels: np.ndarray) -> None:
        """An RGB image, (height, width, 3) uint8."""
        self._each(lambda sink: sink.image(tag, step, pixels))

    def histogram(self, tag: str, step: int, values: np.ndarray) -> None:
        self._each(lambda sink: sink.histogram(tag, step, values))

    def flush(self) -> None:
        """Write what is queued (before a checkpoint, so a resume finds every point before it)."""
        self._each(lambda sink: sink.flush())

    def close(self) -> None:
        self._each(lambda sink: sink.close())
        self.sinks = []

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _each(self, call: Callable[[_Sink], None]) -> None:
        for sink in list(self.sinks):
            try:
                call(sink)
            except OSError as e:  # a full disk, say: the run matters more than its curves
                self.sinks.remove(sink)
                tqdm.write(f"warning: cannot write the training curves to {sink.where} "
                           f"({e.strerror or e}); logging there is off for the rest of the run, "
                           "which trains on", file=sys.stderr)
                with contextlib.suppress(OSError):
                    sink.close()


def run_logger(folder: Path, log: LogConfig, record: dict[str, Any] | None = None,
               resume_step: int | None = None) -> RunLogger:
    """The sinks ``log`` asks for, on the run folder ``folder``; a folder they cannot write or
    a W&B run that cannot start is a one-line error.

    ``resume_step``: the env steps of the checkpoint a run resumes from. TensorBoard then hides
    whatever the stopped run logged after it (``purge_step``), so the curves go on with no
    step twice. A new run starts its event file with a purge at step 0 too: TensorBoard's
    Python reader (``--load_fast=false``) takes a run's first session start for no restart,
    and would otherwise skip the purge of its first resume. ``record`` is the run's
    config.json, which W&B needs: it gets it as its config, and its ``wandb_run_id`` is the
    W&B run's id.
    """
    sinks: list[_Sink] = []
    try:
        if log.tensorboard:
            purge = 0 if resume_step is None else resume_step + 1
            sinks.append(_TensorBoard(Path(folder) / TB_DIR, purge))
        if log.wandb:
            sinks.append(_Wandb(Path(folder), log, record or {}))
    except BaseException:
        RunLogger(sinks).close()
        raise
    return RunLogger(sinks)


def _quiet_writer_thread_errors() -> None:
    """Keep the traceback of an OSError in TensorBoard's writer thread off the terminal (once
    per process): the writer raises it again at the next log call, where `RunLogger` warns."""
    from tensorboard.summary.writer.event_file_writer import _AsyncWriterThread

    previous = threading.excepthook
    if getattr(previous, "__name__", "") == "_skip_writer_os_errors":
        return

    def _skip_writer_os_errors(args: threading.ExceptHookArgs) -> None:
        if not (issubclass(args.exc_type, OSError) and isinstance(args.thread, _AsyncWriterThread)):
            previous(args)

    threading.excepthook = _skip_writer_os_errors


class _TensorBoard:
    """Event files in one folder, through ``torch.utils.tensorboard``."""

    def __init__(self, folder: Path, purge_step: int) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise PacoError("TensorBoard logging needs the tensorboard package (pip install "
                            "tensorboard); or pass --no-tensorboard") from None
        self.where = str(folder)
        _quiet_writer_thread_errors()
        try:
            self.writer = SummaryWriter(self.where, purge_step=purge_step, max_queue=TB_QUEUE)
        except OSError as e:
            raise PacoError(f"cannot write TensorBoard logs to {folder}: {e.strerror or e}; "
                            "pass --no-tensorboard to train without them") from None

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        for tag, value in values.items():
            self.writer.add_scalar(tag, value, step)

    def image(self, tag: str, step: int, pixels: np.ndarray) -> None:
        self.writer.add_image(tag, pixels, step, dataformats="HWC")

    def histogram(self, tag: str, step: int, values: np.ndarray) -> None:
        self.writer.add_histogram(tag, values, step)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class _Wandb:
    """One W&B run per run folder, named after it; a resume continues the same W&B run.

    Its files go to ``RUN/wandb/`` unless ``WANDB_DIR`` says elsewhere. W&B cannot take a
    point back: after a resume the points the stopped run logged past its checkpoint stay, and
    the resumed run's points below the last step W&B holds (online) are dropped, since W&B
    refuses steps that go back.
    """

    def __init__(self, folder: Path, log: LogConfig, record: dict[str, Any]) -> None:
        import wandb

        name = folder.resolve().name
        self.wandb = wandb
        self.where = f"W&B run {name}"
        try:
            self.run = wandb.init(
                project=log.wandb_project, group=log.wandb_group or None, name=name,
                id=record.get("wandb_run_id"), resume="allow", config=record,
                dir=None if os.environ.get("WANDB_DIR") else str(folder),
            )
        except (wandb.Error, OSError) as e:
            first = (str(e).strip().splitlines() or [type(e).__name__])[0].rstrip(".")
            raise PacoError(f"cannot start W&B: {first}; without an account or network, set "
                            "WANDB_MODE=offline to log locally and `wandb sync` later") from None
        self.floor = self.run.step  # what a resumed W&B run already holds

    def _log(self, step: int, values: Mapping[str, Any]) -> None:
        if step >= self.floor:
            self.run.log(dict(values), step=step)

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        self._log(step, values)

    def image(self, tag: str, step: int, pixels: np.ndarray) -> None:
        self._log(step, {tag: self.wandb.Image(pixels)})

    def histogram(self, tag: str, step: int, values: np.ndarray) -> None:
        self._log(step, {tag: self.wandb.Histogram(values)})

    def flush(self) -> None:
        """W&B writes from its own process; nothing to wait for."""

    def close(self) -> None:
        self.run.finish()
