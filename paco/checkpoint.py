"""A run's checkpoints: the file format, their names in a run folder, what a checkpoint
holds, which file a path means, saving (with the best so far), resuming, and rebuilding the
agent from one.

A checkpoint file is a magic line, the SHA-256 of the payload, and a ``torch.save`` payload of
tensors and plain Python values. Loading checks the magic and the hash, then unpickles with
``weights_only=True``, so a crafted file cannot run code. Every write goes to a temporary file
in the same folder and is renamed into place, so a crash never leaves a half-written file.

In a run folder, ``checkpoints/step_<env steps>.ckpt`` are the newest `KEEP_CHECKPOINTS` step
checkpoints and ``checkpoints/best.ckpt`` the one with the best evaluation so far. The rest of
the folder (config.json, metrics.csv) is `paco.run_folder`'s, and the bases shipped with paco
(and their short names) are `paco.bases`'.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import pickle
import re
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from paco.agent import MultiTaskSAC
from paco.config import TrainConfig, from_dict, to_dict
from paco.envs import ACTION_DIM, ALL_TASKS, OBS_DIM
from paco.errors import PacoError
from paco.provenance import versions
from paco.rng import rng_state

MAGIC = b"PACO-CHECKPOINT v1\n"
SUFFIX = ".ckpt"
CHECKPOINT_DIR = "checkpoints"
"""The folder of a run folder that holds its checkpoints."""
BEST_CHECKPOINT = "best.ckpt"
"""In a run's ``checkpoints/``: the checkpoint with the best mean evaluation success so far.
Its name is not ``step_*``, so it is never counted among the newest checkpoints."""
KEEP_CHECKPOINTS = 3
"""How many step checkpoints a run keeps (the newest)."""


# the file

def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Write a checkpoint atomically. Refuses tensors holding NaN or Inf."""
    bad = first_non_finite(payload)
    if bad:
        raise PacoError(f"refusing to write checkpoint {path}: {bad} is NaN or Inf")
    buf = io.BytesIO()
    torch.save(payload, buf)
    body = buf.getvalue()
    digest = hashlib.sha256(body).hexdigest().encode()
    atomic_write_bytes(path, MAGIC + digest + b"\n" + body)


def read_checkpoint(path: Path) -> dict[str, Any]:
    """Load and verify a checkpoint file; any problem is a one-line `PacoError` naming it."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise PacoError(f"checkpoint not found: {path}") from None
    except IsADirectoryError:
        raise PacoError(f"{path} is a directory, not a checkpoint file") from None
    except OSError as e:
        raise PacoError(f"cannot read checkpoint {path}: {e.strerror}") from None
    if not raw.startswith(MAGIC):
        raise BrokenCheckpointError(f"{path} is not a paco checkpoint (bad header)")
    digest, _, body = raw[len(MAGIC):].partition(b"\n")
    if hashlib.sha256(body).hexdigest().encode() != digest:
        raise BrokenCheckpointError(f"checkpoint {path} is corrupted or truncated (checksum mismatch)")
    try:
        payload = torch.load(io.BytesIO(body), map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as e:
        raise BrokenCheckpointError(f"checkpoint {path} holds objects that are not plain data: "
                        f"{error_summary(e)}") from None
    if not isinstance(payload, dict) or not {"config", "tasks", "agent"} <= payload.keys():
        raise BrokenCheckpointError(f"{path} holds no paco checkpoint (no config, tasks and agent)")
    return payload


def error_summary(e: BaseException) -> str:
    """One line from an exception's message: its first line, joined with the second when the
    first only introduces it (as torch's ``Error(s) in loading state_dict ...:`` does), with
    terminal colour codes removed."""
    lines = [ln.strip() for ln in re.sub(r"\x1b\[[0-9;]*m", "", str(e)).splitlines() if ln.strip()]
    if not lines:
        return type(e).__name__
    text = f"{lines[0]} {lines[1]}" if lines[0].endswith(":") and len(lines) > 1 else lines[0]
    return text if len(text) <= 300 else text[:297] + "..."


class BrokenCheckpointError(PacoError):
    """A checkpoint file that was read but holds no valid checkpoint (as opposed to one that
    could not be read at all): its header, checksum or contents are wrong."""


def first_non_finite(obj: Any, where: str = "payload") -> str | None:
    """The dotted path of the first float tensor in ``obj`` holding NaN or Inf, else None."""
    if isinstance(obj, torch.Tensor):
        if obj.is_floating_point() and not bool(torch.isfinite(obj).all()):
            return where
        return None
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, list | tuple):
        items = enumerate(obj)
    else:
        return None
    for k, v in items:
        found = first_non_finite(v, f"{where}.{k}")
        if found:
            return found
    return None


# a run's checkpoint files

def checkpoint_dir(run_dir: Path) -> Path:
    """The folder of a run's checkpoints."""
    return Path(run_dir) / CHECKPOINT_DIR


def checkpoint_name(env_steps: int) -> str:
    return f"step_{env_steps:012d}{SUFFIX}"


def step_checkpoint(run_dir: Path, env_steps: int) -> Path:
    """Where a run keeps its checkpoint of step ``env_steps``."""
    return checkpoint_dir(run_dir) / checkpoint_name(env_steps)


def run_checkpoints(run_dir: Path) -> list[Path]:
    """A run's step checkpoint files, oldest first."""
    return sorted(checkpoint_dir(run_dir).glob(f"step_*{SUFFIX}"))


def best_checkpoint(run_dir: Path) -> Path:
    """Where a run folder keeps its best checkpoint."""
    return checkpoint_dir(run_dir) / BEST_CHECKPOINT


# what a checkpoint holds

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


def to_cpu(obj: Any) -> Any:
    """``obj`` with every tensor in it (in dicts, lists, tuples) copied to the CPU."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(to_cpu(v) for v in obj)
    return obj


# saving into a run, and the best so far

def save_step_checkpoint(run_dir: Path, payload: dict[str, Any],
                         keep: int = KEEP_CHECKPOINTS) -> Path:
    """Write ``checkpoints/step_<env steps>.ckpt``, then delete all but the newest ``keep``
    step checkpoints; return the file written."""
    path = step_checkpoint(run_dir, payload["env_steps"])
    save_checkpoint(path, payload)
    for old in run_checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    return path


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


def selection_of(payload: dict[str, Any], path: Path) -> dict[str, Any] | None:
    """The training evaluation a best checkpoint was chosen on, ``{"mean_success": float,
    "env_steps": int}``, or None for any other checkpoint; a malformed one is broken."""
    if "best" not in payload:
        return None
    try:
        best = payload["best"]
        return {"mean_success": float(best["mean_success"]), "env_steps": int(best["env_steps"])}
    except (KeyError, TypeError, ValueError):
        raise BrokenCheckpointError(f"{path} holds a malformed best-checkpoint record") from None


# which file a path means

def checkpoint_file(path: Path, best: bool = False) -> Path:
    """A checkpoint file, or a run folder meaning its newest checkpoint (with ``best``, its
    best one). `paco.bases.resolve_checkpoint` adds the shipped bases' short names."""
    path = Path(path)
    if best:
        return _best_of(path)
    if path.is_dir():
        found = run_checkpoints(path)
        if not found:
            if _is_run(path):
                raise PacoError(f"run folder {path} has no checkpoint yet")
            raise PacoError(f"{path} is a folder with no paco run or checkpoint in it")
        return found[-1]
    if not path.exists():
        raise PacoError(f"checkpoint not found: {path}")
    return path


def _best_of(run_dir: Path) -> Path:
    if not run_dir.exists():
        raise PacoError(f"run folder not found: {run_dir}")
    if not run_dir.is_dir():
        raise PacoError(f"--best takes a run folder, and {run_dir} is a checkpoint file; "
                        "drop --best to use that file")
    file = best_checkpoint(run_dir)
    if file.exists():
        return file
    if _is_run(run_dir):
        raise PacoError(f"run folder {run_dir} has no {BEST_CHECKPOINT} (paco train writes it "
                        "from its first evaluation on; older runs and paco extend's have none); "
                        "drop --best to use its newest checkpoint")
    raise PacoError(f"{run_dir} is a folder with no paco run in it")


def _is_run(path: Path) -> bool:
    """Whether a folder is a run folder: every run folder has its ``checkpoints/`` from the
    start (see `paco.run_folder.prepare_run_dir`)."""
    return checkpoint_dir(path).is_dir()


# resuming a run, or continuing it in another folder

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


def newest_readable(run_dir: Path) -> tuple[Path, int] | None:
    """A run's newest checkpoint that reads back, and its env steps, without mending the run
    (a broken file is only skipped): what a copy of a run starts from."""
    for file in reversed(run_checkpoints(run_dir)):
        try:
            return file, int(read_checkpoint(file)["env_steps"])
        except PacoError:
            continue
    return None


def copy_checkpoints(file: Path, source: Path, run_dir: Path,
                     payload: dict[str, Any] | None = None) -> None:
    """Put the checkpoint ``file`` of run ``source`` (or ``payload`` under its name: its
    contents changed), and ``source``'s best.ckpt if it has one, into ``run_dir``, so that
    resuming ``run_dir`` continues from ``file``."""
    dest = checkpoint_dir(run_dir) / Path(file).name
    if payload is None:
        atomic_write_bytes(dest, Path(file).read_bytes())
    else:
        save_checkpoint(dest, payload)
    if best_checkpoint(source).exists():
        atomic_write_bytes(best_checkpoint(run_dir), best_checkpoint(source).read_bytes())


# rebuilding the agent

def agent_from_checkpoint(ckpt: dict[str, Any], source: Path | str = "checkpoint",
                          device: torch.device | str = "cpu") -> MultiTaskSAC:
    """Rebuild the agent a checkpoint describes on ``device`` and load its weights and
    optimiser states (loaded after the move, so they land on the parameters' device)."""
    try:
        config = from_dict(ckpt["config"])
        agent = MultiTaskSAC(config.agent, len(ckpt["tasks"]), OBS_DIM, ACTION_DIM)
        agent.load_state_dict(ckpt["agent"])
        agent.to(device)
        if "optimizers" in ckpt:
            for name, opt in agent.optimizers().items():
                opt.load_state_dict(ckpt["optimizers"][name])
    except (KeyError, RuntimeError, ValueError, TypeError, AttributeError, IndexError) as e:
        raise PacoError(f"{source} does not fit this version of paco: {error_summary(e)}") \
            from None
    unknown = [t for t in ckpt["tasks"] if t not in ALL_TASKS]
    if unknown:
        raise PacoError(f"{source} lists tasks that are not Meta-World v3 tasks: "
                        f"{', '.join(map(str, unknown[:3]))}")
    return agent
