"""Every input of ``paco analyze``: run folders, checkpoints, extension reports, paper numbers.

Views never read input files themselves; they take the objects made here, so a new view
needs no new parsing and every bad input is reported the same way (one-line `PacoError`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from continual.record import ExtensionRecord, ForgettingMatrix, StageRecord, format_version
from paco.bases import default_checkpoint, resolve_checkpoint
from paco.config import TrainConfig, from_dict, variant_name
from paco.envs import BENCHMARKS, short_name
from paco.errors import PacoError
from paco.nn import NETWORKS
from paco.policy import Policy, load
from paco.provenance import recorded_path
from paco.run_folder import CONFIG_FILE, EXTENSION_FILE, METRICS_FILE, run_dir_of

METHOD_NAMES = {
    "paco": "PaCo",
    "maskout": "PaCo-Maskout",
    "vanilla": "PaCo-Vanilla",
    "mtsac": "Multi-Task SAC",
}
"""The paper's name for each ``agent.variant`` (Tables 4-6 and Figure 5)."""



@dataclass(frozen=True)
class Setting:
    """What makes runs comparable in one table: the task set and the goal setting."""

    benchmark: str
    """``MT10``, ``MT50``, or ``custom (task, task, ...)`` for any other task list."""
    goals: str
    tasks: tuple[str, ...]

    @property
    def label(self) -> str:
        return f"{self.benchmark}, {self.goals} goals"

    @property
    def slug(self) -> str:
        """A file-name part: ``mt10-random``, or ``3tasks-<hash>-random`` for custom sets."""
        if self.benchmark in ("MT10", "MT50"):
            return f"{self.benchmark.lower()}-{self.goals}"
        digest = hashlib.sha1(",".join(sorted(self.tasks)).encode()).hexdigest()[:6]
        return f"{len(self.tasks)}tasks-{digest}-{self.goals}"


def setting_of(config: TrainConfig, tasks: tuple[str, ...]) -> Setting:
    """The run's setting; an explicit task list equal to MT10's or MT50's counts as that benchmark."""
    benchmark = config.env.benchmark.upper()
    if config.env.tasks:
        named = [b.upper() for b, bt in BENCHMARKS.items() if set(bt) == set(tasks)]
        benchmark = named[0] if named else f"custom ({', '.join(map(short_name, tasks))})"
    return Setting(benchmark, config.env.goals, tuple(sorted(tasks)))


@dataclass(frozen=True)
class Run:
    """One ``paco train`` run folder: its config and its evaluations (``metrics.csv``)."""

    path: Path
    config: TrainConfig
    tasks: tuple[str, ...]
    metrics: pd.DataFrame

    @property
    def variant(self) -> str:
        return variant_name(self.config.agent)

    @property
    def method(self) -> str:
        return METHOD_NAMES.get(self.variant, self.variant)

    @property
    def num_groups(self) -> int | None:
        """K; None for a network with no parameter groups (W fixed, as ``mtsac``'s)."""
        agent = self.config.agent
        return agent.num_groups if NETWORKS[agent.network].learned_w else None

    @property
    def seed(self) -> int:
        return self.config.seed

    @property
    def setting(self) -> Setting:
        return setting_of(self.config, self.tasks)

    @property
    def final_env_steps(self) -> int:
        return int(self.metrics["env_steps"].iloc[-1])


def load_run(path: Path) -> Run:
    """Read one run folder; a missing or empty ``metrics.csv`` is an error naming the run."""
    path = Path(path)
    try:
        saved = json.loads((path / CONFIG_FILE).read_text())
        config, tasks = from_dict(saved["config"]), tuple(saved["tasks"])
    except FileNotFoundError:
        raise PacoError(f"{path} is not a paco run folder (no {CONFIG_FILE})") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, PacoError) as e:
        raise PacoError(f"{path / CONFIG_FILE} is not a paco run config ({e})") from None
    metrics_file = path / METRICS_FILE
    if not metrics_file.exists():
        raise PacoError(f"run {path} has no {METRICS_FILE}; it has not finished an evaluation yet")
    try:
        metrics = pd.read_csv(metrics_file)
    except pd.errors.EmptyDataError:
        metrics = pd.DataFrame()
    except pd.errors.ParserError as e:
        raise PacoError(f"{metrics_file} is not a readable CSV ({str(e).strip()})") from None
    missing = {"env_steps", "mean_success"} - set(metrics.columns)
    if metrics.empty or missing:
        raise PacoError(f"{metrics_file} holds no evaluations (no rows, or no env_steps and "
                        "mean_success columns)")
    for column in ("env_steps", "mean_success"):
        values = pd.to_numeric(metrics[column], errors="coerce")
        bad = ~np.isfinite(values.to_numpy(dtype=float))
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise PacoError(f"{metrics_file}: {column} in data row {row + 1} is "
                            f"{metrics[column].iloc[row]!r}, not a number")
        metrics[column] = values
    metrics["env_steps"] = metrics["env_steps"].astype(int)
    return Run(path, config, tasks, metrics.sort_values("env_steps", ignore_index=True))


def unique_paths(paths: list[Path]) -> list[Path]:
    """``paths`` without repeats of the same file, each kept as first spelled (for printing)."""
    seen: set[Path] = set()
    out = []
    for path in paths:
        if path.resolve() not in seen:
            seen.add(path.resolve())
            out.append(path)
    return out


def find_runs(paths: list[Path]) -> list[Run]:
    """Runs named by ``--runs``: run folders, or folders (sweeps) holding run folders at any depth."""
    found: list[Path] = []
    for path in map(Path, paths):
        if not path.is_dir():
            raise PacoError(f"--runs {path}: no such folder")
        if (path / CONFIG_FILE).exists():
            found.append(path)
        else:
            found += sorted(p.parent for p in path.rglob(CONFIG_FILE))
    extended = [p for p in found if (p / EXTENSION_FILE).exists() and not (p / METRICS_FILE).exists()]
    for path in extended:
        print(f"note: skipping {path}: a `paco extend` folder, not a training run "
              "(see --continual)", file=sys.stderr)
    found = [p for p in found if p not in extended]
    if not found:
        where = ", ".join(map(str, paths))
        raise PacoError(f"no runs found in {where} (a run folder holds {CONFIG_FILE} and "
                        f"{METRICS_FILE}; make one with `paco train`)")
    return [load_run(p) for p in unique_paths(found)]


def group_runs(runs: list[Run]) -> dict[Setting, list[Run]]:
    """Runs by setting: MT10, then MT50, then custom task sets; fixed goals before random."""
    groups: dict[Setting, list[Run]] = {}
    for run in runs:
        groups.setdefault(run.setting, []).append(run)
    rank = {"MT10": 0, "MT50": 1}
    order = sorted(groups, key=lambda s: (rank.get(s.benchmark, 2), s.benchmark, s.goals))
    return {s: groups[s] for s in order}


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: its policy and the composition table W it learned."""

    policy: Policy

    @property
    def path(self) -> Path:
        return self.policy.path

    @property
    def env_steps(self) -> int | None:
        return self.policy.env_steps

    @property
    def run_dir(self) -> Path:
        """The run folder the file sits in (``RUN/checkpoints/*.ckpt``, even if RUN has lost
        its config.json), or the file's own folder."""
        parent = self.path.parent
        return run_dir_of(self.path) or (parent.parent if parent.name == "checkpoints" else parent)

    @property
    def tasks(self) -> list[str]:
        return self.policy.tasks

    @property
    def composition(self) -> np.ndarray:
        """W as a T × K float array, one row per task."""
        return self.policy.composition.numpy().astype(float)

    @property
    def variant(self) -> str:
        return variant_name(self.policy.config.agent)

    @functools.cached_property
    def extensions(self) -> list[Extension]:
        """The ``paco extend`` reports behind the checkpoint (`extension_chain`), read once."""
        return extension_chain(self.run_dir)

    @property
    def grown_groups(self) -> range:
        """The columns of W (groups of Φ) that ``paco extend`` added, found from the
        ``extension.json`` beside the checkpoint; empty for a trained run."""
        k = self.composition.shape[1]
        return range(self.extensions[-1].stages[0].k_before if self.extensions else k, k)

    @property
    def new_tasks(self) -> list[str]:
        """The tasks that ``paco extend`` learned (the stages of `extensions`), in W's row
        order; empty for a trained run."""
        added = {stage.task for ext in self.extensions for stage in ext.stages}
        return [task for task in self.tasks if task in added]

    @property
    def name(self) -> str:
        """``step_000000000400``: the file's stem, used in output names."""
        return self.path.stem

    @property
    def label(self) -> str:
        """Lines for figure titles: the run (its folder, or ``folder/file`` for a checkpoint
        outside any run), the checkpoint's env steps (and whether it is the run's best), and
        for a ``paco extend`` output that each new task's row is its stage's best point."""
        in_run = run_dir_of(self.path) is not None
        run = self.run_dir.name if in_run else f"{self.path.parent.name}/{self.path.name}"
        if self.env_steps is None:
            lines = [run, self.path.name] if in_run else [run]
        else:
            best = "best, " if self.policy.selection else ""
            lines = [run, f"{best}at {self.env_steps:,} env steps"]
        if (self.run_dir / EXTENSION_FILE).exists():
            lines.append("new tasks at their stage's best evaluated point")
        return "\n".join(lines)


def load_checkpoints(paths: list[Path], best: bool = False) -> list[Checkpoint]:
    """Checkpoints from files or run folders; none given means the newest run's newest one
    (with ``best``, each run folder's best one)."""
    files = [resolve_checkpoint(p, best) for p in paths or [default_checkpoint()]]
    return [Checkpoint(load(file)) for file in unique_paths(files)]


@dataclass(frozen=True)
class Extension:
    """A ``paco extend`` report as the analyses use it: its record (`continual.record`), and
    the forgetting matrix as an array (stages × tasks)."""

    path: Path
    record: ExtensionRecord
    success: np.ndarray
    """Success (fraction) on task j after stage i; NaN where it was not measured."""
    budget: int
    """Learning env steps a stage may use (search + growth), over which forward transfer is
    measured; 0 if the report does not say."""

    @property
    def name(self) -> str:
        """The run folder the report is in, which names it in tables and titles."""
        return self.path.parent.name

    @property
    def stages(self) -> tuple[StageRecord, ...]:
        return self.record.stages

    @property
    def tasks(self) -> list[str]:
        """Every task, in the forgetting matrix's column order."""
        return list(self.record.forgetting_matrix.tasks)

    @property
    def stage_labels(self) -> list[str]:
        """The forgetting matrix's rows: ``base``, then each stage's task."""
        return list(self.record.forgetting_matrix.stages)

    @property
    def base_checkpoint(self) -> Path:
        """The checkpoint that was extended, found as the report names it."""
        return recorded_path(self.record.base_checkpoint)

    @property
    def method(self) -> str:
        """``paco`` or ``finetune`` (``paco extend --method``)."""
        return str(self.record.options.get("method", "paco"))

    @property
    def base_policy_floats(self) -> int | None:
        """Floats of the base's policies (Φ and W); None if the report predates it."""
        return self.record.base_policy_floats


def find_extension(path: Path) -> Path:
    """The ``extension.json`` that a file, a run folder or a checkpoint inside one points to."""
    path = Path(path)
    if path.is_file() and path.suffix == ".json":
        return path
    if not path.exists():
        raise PacoError(f"--continual {path}: no such file or folder")
    base = path if path.is_dir() else path.parent
    if base.name == "checkpoints":
        base = base.parent
    for candidate in (base / EXTENSION_FILE, base.parent / EXTENSION_FILE):
        if candidate.exists():
            return candidate
    raise PacoError(f"no {EXTENSION_FILE} in {base} or beside it; `paco extend` writes one")


def load_extension(path: Path) -> Extension:
    """Read an extension report through `continual.record` (formats 1 and 2; a newer one is
    refused); a missing key is an error that names it and the part it is missing from."""
    file = find_extension(path)
    record = _record(file)
    success = _success(file, record.forgetting_matrix)
    if np.nanmax(np.append(success, 0.0)) > 1.0 or np.nanmin(np.append(success, 0.0)) < 0.0:
        raise PacoError(f"{file}: success values must be fractions in [0, 1]")
    options = record.options
    try:
        budget = int(options.get("search_steps", 0)) + (
            int(options.get("grow_steps", 0)) if options.get("grow_groups", 1) else 0)
    except (TypeError, ValueError):
        raise PacoError(f"{file}: options.search_steps and grow_steps must be numbers") from None
    return Extension(file, record, success, budget)


def trained_groups(run_dir: Path) -> int | None:
    """K of the trained run that the ``paco extend`` reports in ``run_dir`` grew from; None
    for a run folder without a report."""
    chain = extension_chain(run_dir)
    return chain[-1].stages[0].k_before if chain else None


def extension_chain(run_dir: Path) -> list[Extension]:
    """The ``paco extend`` reports behind ``run_dir``, its own first; empty for a run folder
    without a report.

    Each report names its base checkpoint; when that is an extended run too (an extend of an
    extend), its report follows, as long as the base is still where the report says.
    """
    chain: list[Extension] = []
    seen: set[Path] = set()
    file = Path(run_dir) / EXTENSION_FILE
    while file.exists() and file.resolve() not in seen:
        seen.add(file.resolve())
        ext = load_extension(file)
        chain.append(ext)
        base = ext.base_checkpoint
        if not base.exists():
            print(f"note: {file} extends {base}, which is gone; groups it may have grown "
                  "are not marked", file=sys.stderr)
            break
        file = (run_dir_of(base) or base.parent) / EXTENSION_FILE
    return chain


def _record(file: Path) -> ExtensionRecord:
    """The report's record. Its stages and forgetting matrix are read one by one first, so
    that a key missing there is named with the part it is missing from (``stages[1]``)."""
    try:
        data = json.loads(file.read_text())
    except json.JSONDecodeError as e:
        raise PacoError(f"{file} is not valid JSON: {e}") from None
    format_version(data, str(file))
    if not isinstance(data.get("stages"), list) or not data["stages"]:
        raise PacoError(f"{file} has no 'stages' list")
    for i, stage in enumerate(data["stages"]):
        _read_part(file, f"stages[{i}]", StageRecord.from_json, stage)
    _read_part(file, "forgetting_matrix", ForgettingMatrix.from_json,
               _need(file, data, "forgetting_matrix", "the report"))
    return ExtensionRecord.from_json(data, str(file))


def _need(file: Path, obj: dict[str, Any], key: str, where: str) -> Any:
    """``obj[key]``; missing, it is an error naming the key and where."""
    if key in obj:
        return obj[key]
    raise PacoError(f"{file}: {where} has no '{key}'")


def _read_part(file: Path, where: str, read: Callable[[Any], object], part: Any) -> None:
    """Read one part of a report with ``read``; a missing key or a value of the wrong type
    is an error naming ``where``."""
    try:
        read(part)
    except KeyError as e:
        raise PacoError(f"{file}: {where} has no {e}") from None
    except (TypeError, ValueError, AttributeError) as e:
        raise PacoError(f"{file}: {where} has a value of the wrong type ({e})") from None


def _success(file: Path, matrix: ForgettingMatrix) -> np.ndarray:
    """The matrix's success as a stages × tasks array, NaN where a task was not yet learned."""
    shape = (len(matrix.stages), len(matrix.tasks))
    widths = sorted({len(row) for row in matrix.success})
    if len(matrix.success) != shape[0] or widths not in ([], [shape[1]]):
        raise PacoError(f"{file}: forgetting_matrix.success has {len(matrix.success)} rows of "
                        f"{' or '.join(map(str, widths)) or 0} values, expected {shape[0]} stages "
                        f"× {shape[1]} tasks")
    values = [[math.nan if v is None else v for v in row] for row in matrix.success]
    return np.array(values, dtype=float).reshape(shape)


DATA_DIR = Path(__file__).parent / "data"
"""The paper's numbers, copied from its tables (shipped as package data)."""


def _data_file(name: str) -> Path:
    return DATA_DIR / name


def paper_results() -> pd.DataFrame:
    """Tables 4, 5 and 6 of the paper: success rate (%) mean and std per method."""
    df = pd.read_csv(_data_file("reference_results.csv"))
    df["total_env_steps"] = df["total_env_steps"].astype("Int64")
    return df


def paper_composition() -> tuple[list[str], np.ndarray]:
    """Figure 7's W (MT10-fixed) as task names and a T × K array."""
    df = pd.read_csv(_data_file("compositional_vectors_mt10_fixed.csv"), index_col="row")
    return [str(c) for c in df.columns], df.to_numpy(dtype=float).T


def paper_hyperparameters() -> pd.DataFrame:
    """Tables 7 and 8 of the paper."""
    return pd.read_csv(_data_file("hyperparameters.csv"), dtype=str)
