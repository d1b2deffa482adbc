"""A run folder's files: reading and writing them, and the checkpoint payloads they hold.

A run folder holds ``config.json`` (full config, versions, Meta-World settings, seed),
``metrics.csv`` (one row per evaluation), ``checkpoints/step_<env steps>.ckpt`` (the newest
few), ``checkpoints/best.ckpt`` (the best evaluation so far) and ``tb/`` (the training curves,
TensorBoard event files; see `paco.logger`). `paco.checkpoint` reads and writes the files
themselves; this module holds what ``paco train`` (and ``paco extend``) put in them, and the
random state a resume restores.
"""

from __future__ import annotations

import contextlib
import csv
import functools
import io
import json
import platform
import random
import shutil
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch

from paco.agent import MultiTaskSAC
from paco.checkpoint import (
    CONFIG_FILE,
    METRICS_FILE,
    BrokenCheckpointError,
    atomic_write_bytes,
    atomic_write_json,
    best_checkpoint,
    checkpoint_name,
    read_checkpoint,
    run_checkpoints,
    save_checkpoint,
    selection_of,
)
from paco.config import TrainConfig, from_dict, to_dict
from paco.envs import metaworld_settings
from paco.errors import PacoError
from paco.logger import new_wandb_id

KEEP_CHECKPOINTS = 3
"""How many step checkpoints a run keeps (the newest)."""


def versions() -> dict[str, str]:
    """Versions of paco and of what its results depend on, with paco's git commit."""
    out = {"python": platform.python_version()}
    for pkg in ("paco", "torch", "metaworld", "mujoco", "gymnasium", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    out["paco_commit"] = source_commit() or "unknown"
    return out


@functools.cache
def source_commit() -> str | None:
    """The git commit of the source tree this process imported paco from, ending in
    ``+dirty`` when tracked files differ from it; None when paco is not run from a git
    checkout of its own (an installed wheel). Read once: later edits are not what runs."""
    root = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(root), *args], capture_output=True,
                                  text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    top = git("rev-parse", "--show-toplevel")
    if top is None or Path(top).resolve() != root:  # e.g. site-packages inside some repo
        return None
    head = git("rev-parse", "HEAD")
    dirty = git("status", "--porcelain", "--untracked-files=no")
    return None if head is None else head + ("+dirty" if dirty else "")



def seed_everything(seed: int) -> np.random.Generator:
    random.seed(seed)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def rng_state(np_rng: np.random.Generator) -> dict[str, Any]:
    """Every random stream a resume must continue: torch's (the CUDA ones too, which draw the
    batches and the update's noise on a GPU), NumPy's run generator and Python's."""
    state = {
        "torch": torch.get_rng_state(),
        "numpy": json.dumps(np_rng.bit_generator.state),
        "python": json.dumps(random.getstate()),
    }
    if torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any], np_rng: np.random.Generator) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():  # a GPU run resumed on a GPU
        for device, cuda_state in enumerate(state["cuda"][: torch.cuda.device_count()]):
            torch.cuda.set_rng_state(cuda_state, device)
    np_rng.bit_generator.state = json.loads(state["numpy"])
    py = json.loads(state["python"])
    random.setstate((py[0], tuple(py[1]), py[2]))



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


def prepare_run_dir(run_dir: Path, resume: bool, overwrite: bool) -> None:
    """Refuse to clobber an existing run unless ``--resume`` or ``--overwrite`` says so."""
    if resume:
        for stale in run_dir.rglob(".*.tmp"):  # left by a write that a kill interrupted
            stale.unlink(missing_ok=True)
        return
    if run_dir.exists() and not run_dir.is_dir():
        raise PacoError(f"run folder {run_dir} is a file, not a folder")
    if run_dir.exists() and any(run_dir.iterdir()):
        if not overwrite:
            raise PacoError(
                f"run folder {run_dir} already exists; use --resume to continue it or "
                "--overwrite to replace it"
            )
        shutil.rmtree(run_dir)
    try:
        (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise PacoError(f"cannot create run folder {run_dir}: {e.strerror}") from None


def fork_run(source: Path, run_dir: Path, overwrite: bool = False) -> Path:
    """Start ``run_dir`` as a copy of ``source`` at its newest valid checkpoint (config.json,
    the metrics up to it, the checkpoint, best.ckpt), so that resuming it continues
    ``source`` while ``source`` stays as it is. config.json records where it came from."""
    read_run_config(source)  # a clear error if it is no run folder
    for ckpt_file in reversed(run_checkpoints(source)):  # source is only read, never mended
        try:
            env_steps = read_checkpoint(ckpt_file)["env_steps"]
            break
        except PacoError:
            continue
    else:
        raise PacoError(f"cannot resume: {source} has no valid checkpoint to continue from")
    prepare_run_dir(run_dir, resume=False, overwrite=overwrite)
    forked = json.loads((source / CONFIG_FILE).read_text()).get("forked_from", [])
    copy_run_files(source, run_dir, env_steps, forked_from=forked + [
        {"run": str(source), "env_steps": env_steps, "at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}])
    atomic_write_bytes(run_dir / "checkpoints" / ckpt_file.name, ckpt_file.read_bytes())
    if best_checkpoint(source).exists():
        atomic_write_bytes(best_checkpoint(run_dir), best_checkpoint(source).read_bytes())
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


def checkpoint_payload(agent: MultiTaskSAC, config: TrainConfig, tasks: list[str], env_steps: int,
                       updates: int, np_rng: np.random.Generator) -> dict[str, Any]:
    """A checkpoint's contents, on CPU; ``paco train`` adds the buffer and env RNG to it."""
    return {
        "format": 1,
        "tasks": list(tasks),
        "config": to_dict(config),
        "versions": versions(),
        "env_steps": env_steps,
        "updates": updates,
        "agent": {k: v.detach().cpu() for k, v in agent.state_dict().items()},
        "optimizers": {k: to_cpu(o.state_dict()) for k, o in agent.optimizers().items()},
        "rng": rng_state(np_rng),
    }


def save_step_checkpoint(run_dir: Path, payload: dict[str, Any]) -> None:
    """Write ``checkpoints/step_<env steps>.ckpt``, then delete all but the newest
    `KEEP_CHECKPOINTS` of them."""
    save_checkpoint(run_dir / "checkpoints" / checkpoint_name(payload["env_steps"]), payload)
    for old in run_checkpoints(run_dir)[:-KEEP_CHECKPOINTS]:
        old.unlink(missing_ok=True)


def to_cpu(obj: Any) -> Any:
    """``obj`` with every tensor in it (in dicts, lists, tuples) copied to the CPU."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(to_cpu(v) for v in obj)
    return obj


def newest_valid_checkpoint(run_dir: Path) -> dict[str, Any] | None:
    """The newest checkpoint that reads back. A broken one is renamed ``*.corrupt`` (kept, but
    no longer counted among the newest checkpoints a run keeps); one that could not be read
    at all (permissions, I/O) is only skipped."""
    for path in reversed(run_checkpoints(run_dir)):
        try:
            return read_checkpoint(path)
        except PacoError as e:
            print(f"warning: {e}{_set_aside(path, e)}; trying an older checkpoint", file=sys.stderr)
    return None


def _set_aside(path: Path, e: PacoError) -> str:
    """Rename a broken checkpoint ``*.corrupt`` (kept, never read as a checkpoint again) and
    say so for the warning; one that could not be read at all is left where it is."""
    if isinstance(e, BrokenCheckpointError):
        aside = path.with_name(path.name + ".corrupt")
        with contextlib.suppress(OSError):
            path.rename(aside)
            return f"; moved it aside to {aside.name}"
    return ""


def is_new_best(score: float, best: dict[str, Any] | None) -> bool:
    """Whether an evaluation's mean success replaces ``best``, the record of the best so far
    (None before the first); ties go to the later evaluation, the one trained longer."""
    return best is None or score >= best["mean_success"]


def save_best(run_dir: Path, payload: dict[str, Any], score: float) -> dict[str, Any]:
    """Write ``checkpoints/best.ckpt`` from a step checkpoint's payload, with the score it was
    chosen on; return that record. It leaves out the replay buffer: nothing resumes from it."""
    record = {"mean_success": score, "env_steps": payload["env_steps"]}
    body = {k: v for k, v in payload.items() if k != "buffer"}
    save_checkpoint(best_checkpoint(run_dir), body | {"best": record})
    return record


def read_best(run_dir: Path) -> dict[str, Any] | None:
    """The score a run's best.ckpt was chosen on (see `selection_of`), so a resumed run knows
    the score to beat; None if it has none. A broken one is moved aside, and one that cannot
    be read is skipped, with a one-line warning: the run goes on as if it had no best."""
    path = best_checkpoint(run_dir)
    if not path.exists():
        return None
    try:
        record = selection_of(read_checkpoint(path), path)
        if record is None:
            raise BrokenCheckpointError(f"{path} holds no score it was chosen on")
        return record
    except PacoError as e:
        print(f"warning: {e}{_set_aside(path, e)}; going on with no best checkpoint so far",
              file=sys.stderr)
        return None


def weigh_resumed(run_dir: Path, ckpt: dict[str, Any], rows: list[dict[str, Any]],
                  best: dict[str, Any] | None) -> dict[str, Any] | None:
    """The best so far, once the resumed checkpoint's own evaluation (its metrics row, if it has
    one) is weighed again: a kill between writing it and best.ckpt, or a run folder without a
    best.ckpt, would otherwise lose it. A best as late or later stays as it is."""
    steps = ckpt["env_steps"]
    if not rows or int(rows[-1]["env_steps"]) != steps:
        return best
    if best is not None and best["env_steps"] >= steps:
        return best
    score = float(rows[-1]["mean_success"])
    if is_new_best(score, best):
        return save_best(run_dir, ckpt, score)
    return best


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
