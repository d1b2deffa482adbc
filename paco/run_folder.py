"""A run folder's records: ``config.json`` (the full config, versions, Meta-World settings,
seed, and when it was created and resumed) and ``metrics.csv`` (one row per evaluation); making
a run folder, and continuing a run in a new one.

A run folder also holds ``checkpoints/`` (`paco.checkpoint` owns them) and ``tb/`` (the
training curves, TensorBoard event files; see `paco.logger`), and, while a process writes it,
``.paco.lock`` (`writing`: one writer at a time).
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import replace
from pathlib import Path
from typing import Any

from paco.checkpoint import (
    CHECKPOINT_DIR,
    atomic_write_bytes,
    checkpoint_dir,
    copy_checkpoints,
    newest_readable,
    read_checkpoint,
)
from paco.config import TrainConfig, from_dict, to_dict
from paco.envs import metaworld_settings
from paco.errors import PacoError
from paco.logger import new_wandb_id
from paco.provenance import portable_path, versions

try:
    import fcntl
except ImportError:  # Windows: no advisory locks, so no locking
    fcntl = None

LOCK_FILE = ".paco.lock"
"""In a run folder while a process writes it: that process's pid, under the advisory lock
that `writing` takes."""

_held: set[Path] = set()
"""The run folders (resolved) whose lock this process holds."""


DEFAULT_ROOT = Path("checkpoints")
"""Where a user's runs go by default: ``checkpoints/`` under the current folder."""
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
EXTENSION_FILE = "extension.json"
"""The report `paco extend` writes in its run folder."""


def atomic_write_json(path: Path, obj: Any) -> None:
    """Write a JSON record (config.json, a report, a manifest) as `atomic_write_bytes` does."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def run_dir_of(file: Path) -> Path | None:
    """The run folder a checkpoint file sits in (``RUN/checkpoints/*.ckpt`` beside
    ``RUN/config.json``), or None for a file outside any run."""
    file = Path(file)
    run = file.parent.parent
    return run if file.parent.name == CHECKPOINT_DIR and (run / CONFIG_FILE).exists() else None


class MetricsLog:
    """``metrics.csv``, rewritten atomically on every row, so it never holds a partial line."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows: list[dict[str, Any]] = []

    def load(self, up_to_env_steps: int) -> None:
        """Keep the rows up to a checkpoint's step (later ones are redone after resume)."""
        if not self.path.exists():
            return
        try:
            with open(self.path, newline="") as f:
                self.rows = [r for r in csv.DictReader(f)
                             if int(r["env_steps"]) <= up_to_env_steps]
        except (KeyError, TypeError, ValueError, csv.Error, UnicodeDecodeError) as e:
            raise PacoError(f"cannot resume: {self.path} is not a readable metrics file ({e}); "
                            "move it aside to start the metrics afresh") from None
        self._write()

    def append(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        self._write()

    def _write(self) -> None:
        if not self.rows:
            atomic_write_bytes(self.path, b"")
            return
        buf = io.StringIO()
        # every row's columns: rows read back from an older run may lack newer columns
        columns = list(dict.fromkeys(k for row in self.rows for k in row))
        writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write_bytes(self.path, buf.getvalue().encode())


@contextmanager
def writing(run_dir: Path) -> Iterator[None]:
    """Hold ``run_dir``'s writer lock (making the folder if missing) while the block runs, so
    that one process at a time writes a run folder: another is refused, with the holder's
    pid, before it changes anything. Readers take no lock. The kernel drops the lock when its
    process ends, even by SIGKILL; a clean end removes the lock file too, and the folder if it
    was made here and nothing was written. A folder this process holds is taken again at no
    cost. Without fcntl (Windows) nothing is locked."""
    run_dir = Path(run_dir)
    created = _make_folder(run_dir)
    key = run_dir.resolve()
    if fcntl is None or key in _held:
        yield
        return
    fd = _lock(run_dir)
    _held.add(key)
    try:
        yield
    finally:
        _held.discard(key)
        _unlock(run_dir, fd)
        if created:
            with suppress(OSError):  # not empty: the run wrote something
                run_dir.rmdir()


def _make_folder(run_dir: Path) -> bool:
    """Make ``run_dir`` if missing; return whether it was made."""
    if run_dir.is_dir():
        return False
    if run_dir.exists():
        raise PacoError(f"run folder {run_dir} is a file, not a folder")
    try:
        run_dir.mkdir(parents=True)
    except OSError as e:
        raise PacoError(f"cannot create run folder {run_dir}: {e.strerror}") from None
    return True


def _lock(run_dir: Path) -> int:
    """Open and lock ``run_dir``'s lock file and write this process's pid into it; refuse when
    another process holds it. Returns the open file."""
    path = run_dir / LOCK_FILE
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise PacoError(f"cannot write run folder {run_dir}: {e.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = _holder(fd)
            os.close(fd)
            if isinstance(e, BlockingIOError):
                raise PacoError(f"{run_dir} is being written by another paco process ({holder}); "
                                "wait for it or stop it") from None
            raise PacoError(f"cannot lock {path}: {e.strerror}") from None
        if _is_current(path, fd):  # else it is a file its last holder removed as it let go
            break
        os.close(fd)
    pid = f"{os.getpid()}\n".encode()
    os.pwrite(fd, pid, 0)  # over a killed holder's pid, then cut to it
    os.ftruncate(fd, len(pid))
    return fd


def _holder(fd: int) -> str:
    """``pid N`` as the lock file ``fd`` names it."""
    first = os.pread(fd, 64, 0).decode(errors="replace").split("\n")[0].strip()
    return f"pid {first}" if first.isdigit() else "pid unknown"


def _is_current(path: Path, fd: int) -> bool:
    """Whether the open file ``fd`` is still the one at ``path``."""
    try:
        return os.path.samestat(os.fstat(fd), os.stat(path))
    except FileNotFoundError:
        return False


def _unlock(run_dir: Path, fd: int) -> None:
    """Remove the lock file (while still holding it, so that a process that opened it before
    sees it gone and makes a new one) and let go of it."""
    path = run_dir / LOCK_FILE
    try:
        if _is_current(path, fd):  # not when the run removed its own folder
            path.unlink()
    finally:
        os.close(fd)


def prepare_run_dir(run_dir: Path, resume: bool, overwrite: bool) -> None:
    """Refuse to clobber an existing run unless ``--resume`` or ``--overwrite`` says so
    (``--overwrite`` keeps the lock file, which the process holds)."""
    if resume:
        for stale in run_dir.rglob(".*.tmp"):  # left by a write that a kill interrupted
            stale.unlink(missing_ok=True)
        return
    if kept := [p for p in run_dir.iterdir() if p.name != LOCK_FILE]:  # writing() made it
        if not overwrite:
            raise PacoError(
                f"run folder {run_dir} already exists; use --resume to continue it or "
                "--overwrite to replace it"
            )
        for path in kept:
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            else:
                path.unlink()
    try:
        checkpoint_dir(run_dir).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise PacoError(f"cannot create run folder {run_dir}: {e.strerror}") from None


def fork_run(source: Path, run_dir: Path, overwrite: bool = False,
             config: TrainConfig | None = None) -> Path:
    """Start ``run_dir`` as a copy of ``source`` at its newest valid checkpoint (config.json,
    the metrics up to it, the checkpoint, best.ckpt), so that resuming it continues
    ``source`` while ``source`` stays as it is. config.json records where it came from.

    A ``config`` whose env settings differ from ``source``'s (a new reward, see
    `paco.commands.train.REWARD_FIELDS`) goes into the copy's config.json and checkpoint, and
    the checkpoint leaves its replay buffer behind: its rewards were paid under the old
    reward, so the copy refills the buffer with its current policy before updating again.
    """
    saved = read_run_config(source)  # a clear error if it is no run folder
    found = newest_readable(source)  # source is only read, never mended
    if found is None:
        raise PacoError(f"cannot resume: {source} has no valid checkpoint to continue from")
    file, env_steps = found
    with writing(run_dir):
        prepare_run_dir(run_dir, resume=False, overwrite=overwrite)
        entry: dict[str, Any] = {"run": portable_path(source), "env_steps": env_steps,
                                 "at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        new_env = config is not None and config.env != saved.env
        if new_env:
            old, new = to_dict(saved.env), to_dict(config.env)
            entry["changed"] = {f"env.{k}": {"from": old[k], "to": new[k]}
                                for k in new if new[k] != old[k]}
        forked = json.loads((source / CONFIG_FILE).read_text()).get("forked_from", [])
        record = copy_run_files(source, run_dir, env_steps, forked_from=forked + [entry])
        payload = None
        if new_env:
            atomic_write_json(run_dir / CONFIG_FILE, record | {
                "config": to_dict(replace(saved, env=config.env)),
                "metaworld": metaworld_settings(config.env)})
            payload = read_checkpoint(file)
            payload.pop("buffer", None)
            payload["config"] = to_dict(replace(from_dict(payload["config"]), env=config.env))
        copy_checkpoints(file, source, run_dir, payload)
        if new_env:
            changes = ", ".join(f"{k} {v['from']} -> {v['to']}" for k, v in entry["changed"].items())
            print(f"the copy trains on with {changes}; the replay buffer, paid under the old "
                  "reward, stays behind", file=sys.stderr)
    print(f"continuing {source} at {env_steps} env steps in {run_dir} ({source} is left as it is)",
          file=sys.stderr)
    return run_dir


def copy_run_files(source: Path, run_dir: Path, env_steps: int, **extra: Any) -> dict[str, Any]:
    """Copy ``source``'s config.json (with ``extra`` keys, and without its W&B id: a copy logs
    as a run of its own) and its metrics up to ``env_steps`` into ``run_dir``; return the
    config record written."""
    record = json.loads((Path(source) / CONFIG_FILE).read_text()) | extra
    record.pop("wandb_run_id", None)
    atomic_write_json(run_dir / CONFIG_FILE, record)
    metrics = Path(source) / METRICS_FILE
    if metrics.exists():
        atomic_write_bytes(run_dir / METRICS_FILE, metrics.read_bytes())
        MetricsLog(run_dir / METRICS_FILE).load(env_steps)
    return record


def write_run_config(run_dir: Path, config: TrainConfig, tasks: list[str],
                     device: object) -> dict[str, Any]:
    """``config.json``: the full config, versions, Meta-World settings; resumes are appended.
    A run that logs to W&B keeps the id of its W&B run there. Returns what it wrote."""
    path = run_dir / CONFIG_FILE
    now = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    old = json.loads(path.read_text()) if path.exists() else {}
    record = run_record(config, tasks, device) | {
        "created": old.get("created", now),
        "resumed": old.get("resumed", []) + ([now] if old else []),
    }
    if "forked_from" in old:
        record["forked_from"] = old["forked_from"]
    wandb_id = old.get("wandb_run_id") or (new_wandb_id() if config.log.wandb else None)
    if wandb_id:
        record["wandb_run_id"] = wandb_id
    atomic_write_json(path, record)
    return record


def run_record(config: TrainConfig, tasks: list[str], device: object) -> dict[str, Any]:
    """What ``config.json`` says of any run: config, tasks, seed, versions, Meta-World settings."""
    return {
        "config": to_dict(config),
        "tasks": list(tasks),
        "seed": config.seed,
        "versions": versions(),
        "metaworld": metaworld_settings(config.env),
        "device": str(device),
    }


def read_run_config(run_dir: Path) -> TrainConfig:
    """The config saved in a run folder's ``config.json``; a missing or broken one is an error."""
    path = Path(run_dir) / CONFIG_FILE
    try:
        return from_dict(json.loads(path.read_text())["config"])
    except FileNotFoundError:
        raise PacoError(f"cannot resume: {run_dir} is not a paco run folder (no {CONFIG_FILE})") \
            from None
    except (OSError, ValueError, KeyError, TypeError, AttributeError, PacoError) as e:
        raise PacoError(f"cannot resume: {path} is not a readable paco run config ({e})") from None
