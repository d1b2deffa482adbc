"""Checkpoint files and run folders: atomic writes, integrity checks, safe loading.

A checkpoint file is a magic line, the SHA-256 of the payload, and a ``torch.save`` payload of
tensors and plain Python values. Loading checks the magic and the hash, then unpickles with
``weights_only=True``, so a crafted file cannot run code. Every write goes to a temporary file
in the same folder and is renamed into place, so a crash never leaves a half-written file.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import re
import sys
import tempfile
from pathlib import Path
from typing import Any

import torch

from paco.errors import PacoError

MAGIC = b"PACO-CHECKPOINT v1\n"
SUFFIX = ".ckpt"
DEFAULT_ROOT = Path("checkpoints")
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
EXTENSION_FILE = "extension.json"
"""The report `paco extend` writes in its run folder."""
MANIFEST_FILE = "manifest.json"
"""In a shipped base's folder: what made it and how it scores (see `paco.bases`)."""
SHIPPED_ROOT = Path(__file__).resolve().parents[1] / "checkpoints"
"""Where the trained bases shipped with paco live: ``checkpoints/NAME/`` of paco's source tree,
each a run folder with a `MANIFEST_FILE`."""
DEFAULT_BASE = "transfer"
"""The shipped base the commands use when the user has no run of their own."""
BEST_CHECKPOINT = "best.ckpt"
"""In a run's ``checkpoints/``: the checkpoint with the best mean evaluation success so far.
Its name is not ``step_*``, so it is never counted among the newest checkpoints."""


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


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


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


def checkpoint_name(env_steps: int) -> str:
    return f"step_{env_steps:012d}{SUFFIX}"


def run_checkpoints(run_dir: Path) -> list[Path]:
    """A run's checkpoint files, oldest first."""
    return sorted((Path(run_dir) / "checkpoints").glob(f"step_*{SUFFIX}"))


def best_checkpoint(run_dir: Path) -> Path:
    """Where a run folder keeps its best checkpoint."""
    return Path(run_dir) / "checkpoints" / BEST_CHECKPOINT


def resolve_checkpoint(path: str | Path, best: bool = False) -> Path:
    """A checkpoint file, or a run folder meaning its newest checkpoint (with ``best``, its
    best one), or the short name of a shipped base (``transfer``). Every command and
    ``paco.load`` resolve what they are given here."""
    path = named(path)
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


def _is_run(path: Path) -> bool:
    return (path / "checkpoints").is_dir() or (path / CONFIG_FILE).exists()


def run_dir_of(file: Path) -> Path | None:
    """The run folder a checkpoint file sits in (``RUN/checkpoints/*.ckpt`` beside
    ``RUN/config.json``), or None for a file outside any run."""
    file = Path(file)
    run = file.parent.parent
    return run if file.parent.name == "checkpoints" and (run / CONFIG_FILE).exists() else None


def shipped_base(name: str) -> Path | None:
    """The folder of the shipped base called ``name``, or None if paco ships none by that name."""
    folder = SHIPPED_ROOT / name
    plain = name and "/" not in name and name not in (".", "..")
    return folder if plain and (folder / MANIFEST_FILE).is_file() else None


def named(path: str | Path) -> Path:
    """``path``, or the shipped base it names when no such file or folder exists here."""
    path = Path(path)
    if path.exists():
        return path
    return shipped_base(str(path)) or path


def shipped_bases() -> list[str]:
    """The names of the bases shipped with paco (none in an installed wheel)."""
    return sorted(p.parent.name for p in SHIPPED_ROOT.glob(f"*/{MANIFEST_FILE}"))


def is_shipped(run_dir: Path) -> bool:
    """Whether a run folder is one of paco's shipped bases (it has a manifest)."""
    return (Path(run_dir) / MANIFEST_FILE).is_file()


def latest_run(root: Path = DEFAULT_ROOT) -> Path:
    """The user's run folder under ``root`` whose newest checkpoint was written last (the
    shipped bases are not the user's runs)."""
    runs = {p.parent.parent for p in Path(root).glob(f"*/checkpoints/step_*{SUFFIX}")}
    runs = {r for r in runs if not is_shipped(r)}
    if not runs:
        raise PacoError(f"no checkpoints under {root}/; train one with `paco train` or pass --checkpoint")
    return max(runs, key=lambda r: run_checkpoints(r)[-1].stat().st_mtime)


def default_checkpoint(root: Path = DEFAULT_ROOT) -> Path:
    """What a command uses when no ``--checkpoint`` is given: the user's newest run under
    ``root`` (their own work comes first), else the shipped `DEFAULT_BASE`; one line on stderr
    says which."""
    try:
        run = latest_run(root)
    except PacoError:
        base = shipped_base(DEFAULT_BASE)
        if base is None:
            raise
        print(f"no run of your own under {root}/: using the shipped base {DEFAULT_BASE!r} "
              f"({base}; see checkpoints/README.md)", file=sys.stderr, flush=True)
        return base
    print(f"using your newest run, {run} (name --checkpoint {DEFAULT_BASE} for the shipped base)",
          file=sys.stderr, flush=True)
    return run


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
