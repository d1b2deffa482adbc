"""What ``extension.json`` holds, as typed records: one format for every writer and reader.

`ExtensionRecord.to_json` writes format 2 (a ``format`` key). `ExtensionRecord.from_json`
also reads format 1, the reports written before the key existed (older ones lack some keys,
which load as None), and refuses a format it does not know.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from paco.errors import PacoError

FORMAT = 2
"""The format `ExtensionRecord.to_json` writes; 1 is the reports' format before it had a key."""
Json = dict[str, Any]


def _floats(values: Any) -> tuple[float, ...]:
    return tuple(float(v) for v in values)


@dataclass(frozen=True)
class CurvePoint:
    """One evaluation of the new task: its step in the stage, its score and w_new there."""

    steps: int
    success: float
    ret: float
    w: tuple[float, ...]

    def to_json(self) -> Json:
        return {"steps": self.steps, "success": self.success, "return": self.ret, "w": list(self.w)}

    @classmethod
    def from_json(cls, d: Json) -> CurvePoint:
        return cls(int(d["steps"]), float(d["success"]), float(d["return"]), _floats(d["w"]))


@dataclass(frozen=True)
class Candidate:
    """A point the subspace already holds (an old task's w, or their mean), as scored."""

    name: str
    chosen: bool
    success: float
    ret: float
    w: tuple[float, ...]

    def to_json(self) -> Json:
        return {"name": self.name, "chosen": self.chosen, "success": self.success,
                "return": self.ret, "w": list(self.w)}

    @classmethod
    def from_json(cls, d: Json) -> Candidate:
        return cls(str(d["name"]), bool(d["chosen"]), float(d["success"]), float(d["return"]),
                   _floats(d["w"]))


@dataclass(frozen=True)
class Best:
    """A phase's best score; the search's also has its point w."""

    success: float
    ret: float
    w: tuple[float, ...] | None = None

    def to_json(self) -> Json:
        return {"success": self.success, "return": self.ret} | (
            {} if self.w is None else {"w": list(self.w)})

    @classmethod
    def from_json(cls, d: Json) -> Best:
        return cls(float(d["success"]), float(d["return"]), None if "w" not in d else _floats(d["w"]))


_SEARCH_KEYS = ("strategy", "candidates", "curve", "steps", "updates", "best", "diverged_at",
                "gave_up_at")
_GROWTH_KEYS = ("groups", "curve", "steps", "updates", "best", "diverged_at")


def _stats(d: Json, known: tuple[str, ...]) -> Json:
    """A phase's other keys: what its learner counted (updates masked, critic losses) or
    CMA-ES's sigma0, popsize and generations."""
    return {k: v for k, v in d.items() if k not in known}


def _optional_int(value: Any) -> int | None:
    return None if value is None else int(value)


@dataclass(frozen=True)
class SearchRecord:
    """The subspace search: the candidates, the search's curve and its best point."""

    strategy: str
    candidates: tuple[Candidate, ...]
    curve: tuple[CurvePoint, ...]
    steps: int
    updates: int
    best: Best
    diverged_at: int | None
    gave_up_at: int | None
    stats: Json
    """The phase's counters beyond these fields, as its learner or strategy reported them."""

    @property
    def chosen(self) -> str:
        return next(c.name for c in self.candidates if c.chosen)

    def to_json(self) -> Json:
        return {"strategy": self.strategy, "candidates": [c.to_json() for c in self.candidates],
                "curve": [p.to_json() for p in self.curve], "steps": self.steps,
                "updates": self.updates, "best": self.best.to_json(),
                "diverged_at": self.diverged_at, "gave_up_at": self.gave_up_at, **self.stats}

    @classmethod
    def from_json(cls, d: Json) -> SearchRecord:
        return cls(str(d["strategy"]), tuple(map(Candidate.from_json, d["candidates"])),
                   tuple(map(CurvePoint.from_json, d["curve"])), int(d["steps"]),
                   int(d["updates"]), Best.from_json(d["best"]), _optional_int(d["diverged_at"]),
                   _optional_int(d.get("gave_up_at")), _stats(d, _SEARCH_KEYS))


@dataclass(frozen=True)
class GrowthRecord:
    """Growth (or fine-tuning): the new groups' SAC phase, its curve and best score."""

    groups: int
    curve: tuple[CurvePoint, ...]
    steps: int
    updates: int
    best: Best
    diverged_at: int | None
    stats: Json
    """The phase's counters beyond these fields, as its learner reported them."""

    def to_json(self) -> Json:
        return {"groups": self.groups, "curve": [p.to_json() for p in self.curve],
                "steps": self.steps, "updates": self.updates, "best": self.best.to_json(),
                "diverged_at": self.diverged_at, **self.stats}

    @classmethod
    def from_json(cls, d: Json) -> GrowthRecord:
        return cls(int(d["groups"]), tuple(map(CurvePoint.from_json, d["curve"])), int(d["steps"]),
                   int(d["updates"]), Best.from_json(d["best"]), _optional_int(d["diverged_at"]),
                   _stats(d, _GROWTH_KEYS))


@dataclass(frozen=True)
class OldTasksCheck:
    """The forgetting check of a stage: the old tasks' success and action drift."""

    success_before: dict[str, float]
    success_after: dict[str, float]
    action_diff_by_path: dict[str, float]
    max_abs_action_diff: float
    probe_observations: int

    def to_json(self) -> Json:
        return {"success_before": self.success_before, "success_after": self.success_after,
                "action_diff_by_path": self.action_diff_by_path,
                "max_abs_action_diff": self.max_abs_action_diff,
                "probe_observations": self.probe_observations}

    @classmethod
    def from_json(cls, d: Json) -> OldTasksCheck:
        return cls(dict(d["success_before"]), dict(d["success_after"]),
                   dict(d["action_diff_by_path"]), float(d["max_abs_action_diff"]),
                   int(d["probe_observations"]))


@dataclass(frozen=True)
class StageTransfer:
    """A stage's forward transfer against its reference: the value and the steps it spans, or
    None and the reason where the reference was not on the stage's grid."""

    value: float | None
    steps: int | None = None
    note: str | None = None

    def to_json(self) -> Json:
        out: Json = {"forward_transfer": self.value}
        if self.steps is not None:
            out["forward_transfer_steps"] = self.steps
        if self.note is not None:
            out["forward_transfer_note"] = self.note
        return out

    @classmethod
    def from_json(cls, d: Json) -> StageTransfer | None:
        """The stage's transfer; None for a stage that had no reference (no key)."""
        if "forward_transfer" not in d:
            return None
        value = d["forward_transfer"]
        return cls(None if value is None else float(value),
                   _optional_int(d.get("forward_transfer_steps")), d.get("forward_transfer_note"))


@dataclass(frozen=True)
class StageRecord:
    """One stage: the new task, what was decided, the phases, and the checks after it."""

    task: str
    decision: str
    threshold: float
    k_before: int
    k_after: int
    policy_floats: int | None
    """Floats of all tasks' policies (Φ and W) after the stage; None in older reports."""
    search: SearchRecord
    growth: GrowthRecord | None
    episodes: int
    steps: int
    updates: int
    eval_steps: int
    success: float
    distinct_episodes: int | None
    """How many of the success table's episodes differ; None in older reports."""
    old_tasks: OldTasksCheck
    transfer: StageTransfer | None
    wall_time_s: float

    @property
    def curve(self) -> list[tuple[float, float]]:
        """(step, success) of the search's points, then growth's: at the step where they meet,
        growth's point comes last, since its policy is the one that acts from there."""
        growth = self.growth.curve if self.growth else ()
        return [(p.steps, p.success) for p in (*self.search.curve, *growth)]

    def to_json(self) -> Json:
        out: Json = {"task": self.task, "decision": self.decision, "threshold": self.threshold,
                     "k_before": self.k_before, "k_after": self.k_after}
        if self.policy_floats is not None:
            out["policy_floats"] = self.policy_floats
        out |= {"search": self.search.to_json(),
                "growth": self.growth.to_json() if self.growth else None,
                "episodes": self.episodes, "steps": self.steps, "updates": self.updates,
                "eval_steps": self.eval_steps, "success": self.success}
        if self.distinct_episodes is not None:
            out["distinct_episodes"] = self.distinct_episodes
        out["old_tasks"] = self.old_tasks.to_json()
        if self.transfer is not None:
            out |= self.transfer.to_json()
        return out | {"wall_time_s": self.wall_time_s}

    @classmethod
    def from_json(cls, d: Json) -> StageRecord:
        return cls(str(d["task"]), str(d["decision"]), float(d["threshold"]), int(d["k_before"]),
                   int(d["k_after"]), _optional_int(d.get("policy_floats")),
                   SearchRecord.from_json(d["search"]),
                   GrowthRecord.from_json(d["growth"]) if d["growth"] else None,
                   int(d["episodes"]), int(d["steps"]), int(d["updates"]), int(d["eval_steps"]),
                   float(d["success"]), _optional_int(d.get("distinct_episodes")),
                   OldTasksCheck.from_json(d["old_tasks"]), StageTransfer.from_json(d),
                   float(d["wall_time_s"]))


Row = tuple[float | None, ...]


@dataclass(frozen=True)
class ForgettingMatrix:
    """Every task's success after the base (row 0) and after each stage (None: not yet
    learned)."""

    tasks: tuple[str, ...]
    stages: tuple[str, ...]
    success: tuple[Row, ...]

    def with_row(self, stage: str, row: Row) -> ForgettingMatrix:
        return ForgettingMatrix(self.tasks, (*self.stages, stage), (*self.success, row))

    def to_json(self) -> Json:
        return {"tasks": list(self.tasks), "stages": list(self.stages),
                "success": [list(r) for r in self.success]}

    @classmethod
    def from_json(cls, d: Json) -> ForgettingMatrix:
        return cls(tuple(map(str, d["tasks"])), tuple(map(str, d["stages"])),
                   tuple(tuple(None if v is None else float(v) for v in r) for r in d["success"]))


@dataclass(frozen=True)
class SequenceMetrics:
    """Continual World's average success and forgetting (`continual.report.sequence_metrics`)."""

    average_success: float | None
    forgetting: dict[str, float | None]
    mean_forgetting: float | None

    def to_json(self) -> Json:
        return {"average_success": self.average_success, "forgetting": self.forgetting,
                "mean_forgetting": self.mean_forgetting}

    @classmethod
    def from_json(cls, d: Json) -> SequenceMetrics:
        return cls(d["average_success"], dict(d["forgetting"]), d["mean_forgetting"])


@dataclass(frozen=True)
class TransferSummary:
    """Forward transfer per new task (None where it has none) and their mean."""

    per_task: dict[str, float | None]
    mean: float | None

    def to_json(self) -> Json:
        return {"per_task": self.per_task, "mean": self.mean}

    @classmethod
    def from_json(cls, d: Json) -> TransferSummary:
        return cls(dict(d["per_task"]), d["mean"])


@dataclass(frozen=True)
class ExtensionRecord:
    """A ``paco extend`` run: its base, plan and options, and every finished stage."""

    base_checkpoint: str
    base_tasks: tuple[str, ...]
    base_policy_floats: int | None
    new_tasks: tuple[str, ...]
    options: Json
    """`ExtendOptions` as the run recorded them (its recipe and resolved settings included);
    older reports hold the options of their time."""
    references: dict[str, str] | None
    """The --reference run of each new task that has one; None in older reports."""
    eval_seed: int
    eval_distinct_episodes: int | None
    stages: tuple[StageRecord, ...]
    forgetting_matrix: ForgettingMatrix
    metrics: SequenceMetrics | None
    forward_transfer: TransferSummary | None
    checkpoint: str | None
    """The extended checkpoint after the last stage; None before the first stage ends."""
    report: str

    @property
    def recipe(self) -> str | None:
        """The recipe the run's settings came from; None for a report from before recipes."""
        return self.options.get("recipe")

    def to_json(self) -> Json:
        out: Json = {"format": FORMAT, "base_checkpoint": self.base_checkpoint,
                     "base_tasks": list(self.base_tasks)}
        if self.base_policy_floats is not None:
            out["base_policy_floats"] = self.base_policy_floats
        out |= {"new_tasks": list(self.new_tasks), "options": self.options}
        if self.references is not None:
            out["references"] = self.references
        out["eval_seed"] = self.eval_seed
        if self.eval_distinct_episodes is not None:
            out["eval_distinct_episodes"] = self.eval_distinct_episodes
        out |= {"stages": [s.to_json() for s in self.stages],
                "forgetting_matrix": self.forgetting_matrix.to_json()}
        for key, part in (("metrics", self.metrics), ("forward_transfer", self.forward_transfer)):
            if part is not None:
                out[key] = part.to_json()
        if self.checkpoint is not None:
            out["checkpoint"] = self.checkpoint
        return out | {"report": self.report}

    @classmethod
    def from_json(cls, d: Json, where: str = "the report") -> ExtensionRecord:
        """The record of a format-1 or format-2 report; anything else is a one-line error."""
        format_version(d, where)
        try:
            return cls(
                str(d["base_checkpoint"]), tuple(d["base_tasks"]),
                _optional_int(d.get("base_policy_floats")), tuple(d["new_tasks"]),
                dict(d["options"]), None if "references" not in d else dict(d["references"]),
                int(d["eval_seed"]), _optional_int(d.get("eval_distinct_episodes")),
                tuple(map(StageRecord.from_json, d["stages"])),
                ForgettingMatrix.from_json(d["forgetting_matrix"]),
                SequenceMetrics.from_json(d["metrics"]) if "metrics" in d else None,
                TransferSummary.from_json(d["forward_transfer"]) if "forward_transfer" in d else None,
                None if d.get("checkpoint") is None else str(d["checkpoint"]), str(d["report"]))
        except KeyError as e:
            raise PacoError(f"{where} is not a readable extension report: it has no {e}") from None
        except (TypeError, ValueError, AttributeError) as e:
            raise PacoError(f"{where} is not a readable extension report ({e})") from None


def format_version(data: Any, where: str) -> int:
    """The format of a report's JSON: 1 without a ``format`` key, else the key's value; one this
    paco cannot read (a newer paco's) is a one-line error naming it."""
    if not isinstance(data, dict):
        raise PacoError(f"{where} is not a readable extension report (not a JSON object)")
    version = data.get("format", 1)
    if version not in (1, FORMAT):
        raise PacoError(f"{where} is an extension report of format {version!r}; this paco reads "
                        f"formats 1 and {FORMAT} (a newer paco wrote it)")
    return int(version)


def read_record(file: Path) -> ExtensionRecord:
    """The record in the ``extension.json`` file ``file``."""
    try:
        data = json.loads(file.read_text())
    except OSError as e:
        raise PacoError(f"cannot read {file}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise PacoError(f"{file} is not valid JSON: {e}") from None
    return ExtensionRecord.from_json(data, str(file))
