"""A run folder's records: ``config.json`` (the full config, versions, Meta-World settings,
seed, and when it was created and resumed) and ``metrics.csv`` (one row per evaluation); making
a run folder, and continuing a run in a new one.

A run folder also holds ``checkpoints/`` (`paco.checkpoint` owns them) and ``tb/`` (the
training curves, TensorBoard event files; see `paco.logger`).
"""

from __future__ import annotations

import csv
import io
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from paco.checkpoint import (
    CONFIG_FILE,
    METRICS_FILE,
    atomic_write_bytes,
    atomic_write_json,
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
        checkpoint_dir(run_dir).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise PacoError(f"cannot create run folder {run_dir}: {e.strerror}") from None


def fork_run(source: Path, run_dir: Path, overwrite: bool = False,
             config: TrainConfig | None = None) -> Path:
    """Start ``run_dir`` as a copy of ``source`` at its newest valid checkpoint (config.json,
    the metrics up to it, the checkpoint, best.ckpt), so that resuming it continues
    ``source`` while ``source`` stays as it is. config.json records where it came from.

    A ``config`` whose env settings differ from ``source``'s (a new reward, see
    `paco.train_command.REWARD_FIELDS`) goes into the copy's config.json and checkpoint, and
    the checkpoint leaves its replay buffer behind: its rewards were paid under the old
    reward, so the copy refills the buffer with its current policy before updating again.
    """
    saved = read_run_config(source)  # a clear error if it is no run folder
    found = newest_readable(source)  # source is only read, never mended
    if found is None:
        raise PacoError(f"cannot resume: {source} has no valid checkpoint to continue from")
    file, env_steps = found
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
