"""``paco extend``: learn new tasks, one stage each, on top of a trained checkpoint.

The old checkpoint is only read. The result is a new run folder that ``paco.load``,
``paco eval``, ``paco analyze`` and a further ``paco extend`` read like a trained one:

- ``config.json``: as ``paco train`` writes it, for the old tasks plus the new ones;
- ``checkpoints/step_<n>.ckpt``: the extended agent after the latest stage;
- ``extension.json``: every stage's decision, curves and checks, and the forgetting matrix;
- ``tb/``: the same curves as TensorBoard event files, written while the stages run, on the
  axis of the checkpoint's env steps: each stage's search and growth curves
  (``search_success/TASK``, ``growth_return/TASK``, ...), and every task's success after each
  stage (``success/TASK``, ``success/mean``) with K (``groups/K``).
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from continual.growth import refuse_unfreezable
from continual.options import ExtendOptions, validate
from continual.record import (
    Best,
    Candidate,
    CurvePoint,
    ExtensionRecord,
    ForgettingMatrix,
    GrowthRecord,
    OldTasksCheck,
    SearchRecord,
    SequenceMetrics,
    StageRecord,
    StageTransfer,
    TransferSummary,
    read_record,
)
from continual.report import (
    Curve,
    forward_transfer,
    matched_curves,
    reference_curve,
    sequence_metrics,
)
from continual.sac import TaskLearner
from continual.scoring import PointHook, Scorer
from continual.search import SearchResult
from continual.stage import GrowthResult, StageOutcome, learn_task
from paco.agent import MultiTaskSAC
from paco.bases import load_checkpoint, refuse_shipped
from paco.checkpoint import (
    agent_from_checkpoint,
    checkpoint_dir,
    checkpoint_payload,
    save_step_checkpoint,
)
from paco.config import EVAL_SEED, LogConfig, TrainConfig, from_dict, replay_capacity
from paco.envs import make_vector_env, resolve_tasks, short_name
from paco.errors import PacoError
from paco.evaluate import distinct_episodes, evaluate_planned, plan_episodes
from paco.logger import RunLogger, run_logger
from paco.nn import NETWORKS
from paco.provenance import portable_path, recorded_path
from paco.rng import restore_rng, seed_everything
from paco.run_folder import CONFIG_FILE, EXTENSION_FILE, atomic_write_json, run_dir_of, run_record, writing

SCORE_SEED = 2_000_003
"""Offset of the reset seed of the scoring episodes (kept apart from the success tables')."""


@dataclass
class Base:
    """The checkpoint being extended."""

    file: Path
    ckpt: dict[str, Any]
    config: TrainConfig
    agent: MultiTaskSAC

    @property
    def tasks(self) -> list[str]:
        return list(self.ckpt["tasks"])


def load_base(path: Path) -> Base:
    """Load a checkpoint to extend; mtsac and mismatched checkpoints are one-line errors."""
    ckpt, file = load_checkpoint(path)
    try:
        config = from_dict(ckpt["config"])
    except (KeyError, TypeError):
        raise PacoError(f"{file} has no readable config; it was not written by paco train") from None
    if not NETWORKS[config.agent.network].learned_w:
        raise PacoError(f"{file} is a {config.agent.network} (mtsac) checkpoint, with no parameter "
                        "groups; paco extend needs a compositional one (variant paco, maskout or "
                        "vanilla)")
    agent = agent_from_checkpoint(ckpt, file)
    refuse_unfreezable(str(file), actor=agent.actor, critic=agent.critic)
    return Base(file, ckpt, config, agent)


def new_task_list(names: list[str], base: Base, sequence: str | None = None) -> list[str]:
    """Resolve the new tasks; a task the checkpoint already has is an error, except in a
    named ``sequence``, which skips it with a note (CW10 shares tasks with MT10)."""
    tasks = list(resolve_tasks(names))
    if sequence is not None:
        known = [t for t in tasks if t in base.tasks]
        tasks = [t for t in tasks if t not in base.tasks]
        if not tasks:
            raise PacoError(f"every task of {sequence} is already in {base.file}")
        if known:
            print(f"note: {sequence}: skipping {', '.join(known)}, already in {base.file}",
                  file=sys.stderr)
    for task in tasks:
        if task in base.tasks:
            raise PacoError(f"{task} is already in {base.file} (its tasks: {', '.join(base.tasks)}); "
                            f"to measure it, run `paco eval --checkpoint {base.file}`")
    return tasks


def default_out(base: Base, tasks: list[str], seed: int, root: Path) -> Path:
    run = run_dir_of(base.file)
    name = run.name if run else base.file.stem
    what = short_name(tasks[0]) + (f"+{len(tasks) - 1}" if len(tasks) > 1 else "")
    return root / f"extend-{name}-{what}-s{seed}-{time.strftime('%Y%m%d-%H%M%S')}"


def prepare_out(out: Path, base: Base) -> None:
    """Create the output folder; refuse a non-empty one, or one inside the old run."""
    refuse_shipped(out, "--out")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise PacoError(f"--out {out} already exists and is not empty; pick a new folder")
    run = run_dir_of(base.file)
    if run is not None:
        r, o = run.resolve(), out.resolve()
        if o == r or r in o.parents:
            raise PacoError(f"--out {out} is inside the checkpoint's run folder {run}; "
                            "paco extend never writes there")
    try:
        checkpoint_dir(out).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise PacoError(f"cannot create --out {out}: {e.strerror}") from None


def success_table(agent: MultiTaskSAC, config: TrainConfig, tasks: list[str],
                  episodes: int) -> tuple[np.ndarray, torch.Tensor]:
    """Per-task success, as ``paco eval`` measures it (its default seed, EVAL_SEED), and the
    observations the policies visited, (T, steps, 39): the probe for the next stage's
    forgetting check."""
    envs = make_vector_env(tasks, config.env, config.seed, planned=True)
    seen: list[np.ndarray] = []

    def policy(obs: np.ndarray) -> np.ndarray:
        seen.append(np.array(obs, dtype=np.float32))  # a copy: envs may reuse the array
        return agent.eval_actions(obs)

    plan = plan_episodes((EVAL_SEED,), episodes, config.env.goals, config.eval_init_noise)
    success = evaluate_planned(policy, envs, plan).success
    envs.close()
    return success, torch.from_numpy(np.stack(seen, axis=1))


@torch.inference_mode()
def action_drift(old: MultiTaskSAC, new: MultiTaskSAC, probe: torch.Tensor) -> dict[str, float]:
    """Largest |difference| between old and new deterministic actions of the old tasks, per
    path a policy acts through (they run different kernels):

    - ``all_tasks_batch``: every task at once on all probe observations (training batches);
    - ``all_tasks_step``: every task at once on one observation each (stepping the envs, as
      ``paco train``, ``paco eval`` and the search do);
    - ``one_task_batch`` and ``one_task_step``: one task on many observations, or on one
      (``paco.load(...).act``).
    """
    t = old.num_tasks
    w_old, w_new = old.composition, new.composition[:t]

    def gap(a: torch.Tensor, b: torch.Tensor) -> float:
        return float((a - b).abs().max())

    def all_tasks(x: torch.Tensor) -> float:
        return gap(old.act(x, deterministic=True),
                   new.act(torch.cat([x, x[:1]]), deterministic=True)[:t])

    def one_task(i: int, x: torch.Tensor) -> float:
        return gap(old.actor.deterministic(x, w_old[i]), new.actor.deterministic(x, w_new[i]))

    steps = range(probe.shape[1])
    return {
        "all_tasks_batch": all_tasks(probe),
        "all_tasks_step": max(all_tasks(probe[:, j:j + 1]) for j in steps),
        "one_task_batch": max(one_task(i, probe[i]) for i in range(t)),
        "one_task_step": max(one_task(i, probe[i, j:j + 1]) for i in range(t) for j in steps),
    }


def _old_tasks_check(old: MultiTaskSAC, new: MultiTaskSAC, tasks: list[str], before: np.ndarray,
                     after: np.ndarray, probe: torch.Tensor) -> OldTasksCheck:
    """The forgetting check of a stage: action drift per path, and success before and after."""
    drift = action_drift(old, new, probe)
    return OldTasksCheck(
        success_before=dict(zip(tasks, map(float, before), strict=True)),
        success_after=dict(zip(tasks, map(float, after[: len(tasks)]), strict=True)),
        action_diff_by_path=drift,
        max_abs_action_diff=max(drift.values()),
        probe_observations=int(probe.shape[0] * probe.shape[1]),
    )


def _transfer_summary(stages: tuple[StageRecord, ...]) -> TransferSummary:
    """Forward transfer per task (None where no reference was given) and their mean."""
    per_task = {s.task: s.transfer.value if s.transfer else None for s in stages}
    values = [v for v in per_task.values() if v is not None]
    return TransferSummary(per_task, float(np.mean(values)) if values else None)


def _transfer(task: str, curve: Curve, reference: Curve, budget: int) -> StageTransfer:
    """The stage's forward transfer against its reference, and the steps it spans; None,
    with a note, when the reference was not evaluated on the stage's grid."""
    try:
        _, _, span = matched_curves(curve, reference, budget)
        value = forward_transfer(curve, reference, budget)
    except ValueError as e:
        print(f"note: {task}: no forward transfer: {e}", file=sys.stderr)
        return StageTransfer(None, note=str(e))
    return StageTransfer(value, steps=int(span))


def policy_floats(agent: MultiTaskSAC) -> int:
    """Floats that the policies of all tasks take: the actor's parameters (Φ) and W."""
    return sum(p.numel() for p in agent.actor.parameters()) + agent.composition.numel()


def _phase_stats(stats: dict[str, Any]) -> dict[str, Any]:
    """A phase's counters other than its updates (which the phase's record holds)."""
    return {k: v for k, v in stats.items() if k != "updates"}


def _search_record(found: SearchResult, strategy: str) -> SearchRecord:
    return SearchRecord(
        strategy=strategy, candidates=tuple(map(Candidate.from_json, found.candidates)),
        curve=tuple(map(CurvePoint.from_json, found.curve)), steps=found.steps,
        updates=found.updates, best=Best.from_json({**found.score.as_dict(), "w": found.w.tolist()}),
        diverged_at=found.diverged_at, gave_up_at=found.gave_up_at, stats=_phase_stats(found.stats))


def _growth_record(growth: GrowthResult, groups: int) -> GrowthRecord:
    return GrowthRecord(
        groups=groups, curve=tuple(map(CurvePoint.from_json, growth.curve)), steps=growth.steps,
        updates=growth.updates, best=Best.from_json(growth.score.as_dict()),
        diverged_at=growth.diverged_at, stats=_phase_stats(growth.stats))


@dataclass(frozen=True)
class _StageChecks:
    """What a stage is measured by once it has learned: its task's success as ``paco eval``
    measures it, the forgetting check, and the stage's timing."""

    success: float
    old_tasks: OldTasksCheck
    eval_steps: int
    started: float


def _stage_record(task: str, outcome: StageOutcome, opts: ExtendOptions, episodes: int,
                  k_before: int, distinct: int | None, checks: _StageChecks) -> StageRecord:
    k_after = int(outcome.agent.composition.shape[1])
    return StageRecord(
        task=task, decision=outcome.decision, threshold=opts.threshold, k_before=k_before,
        k_after=k_after, policy_floats=policy_floats(outcome.agent),
        search=_search_record(outcome.found, opts.search),
        growth=None if outcome.growth is None else _growth_record(outcome.growth, k_after - k_before),
        episodes=episodes, steps=outcome.steps, updates=outcome.updates,
        eval_steps=checks.eval_steps, success=checks.success, distinct_episodes=distinct,
        old_tasks=checks.old_tasks, transfer=None,
        wall_time_s=round(time.time() - checks.started, 1))


def _write_run(out: Path, payload: dict[str, Any], config: TrainConfig,
               record: ExtensionRecord) -> ExtensionRecord:
    """Write the latest stage's checkpoint (replacing the previous one), config.json and
    extension.json; return the record, which now names the checkpoint."""
    path = save_step_checkpoint(out, payload, keep=1)
    atomic_write_json(out / CONFIG_FILE, run_record(config, list(config.env.tasks), "cpu") | {
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "extended_from": portable_path(Path(record.base_checkpoint)),
    })
    record = replace(record, checkpoint=portable_path(path))
    atomic_write_json(out / EXTENSION_FILE,
                      replace(record, report=portable_path(out / EXTENSION_FILE)).to_json())
    return record


def _log_success(logger: RunLogger, env_steps: int, tasks: list[str], success: np.ndarray,
                 groups: int) -> None:
    """Every task's success after a stage (the base's at the start), their mean, and K."""
    values = {f"success/{t}": float(s) for t, s in zip(tasks, success, strict=True)}
    logger.scalars(env_steps, values | {"success/mean": float(success.mean()),
                                        "groups/K": float(groups)})
    logger.flush()


def _curve_logger(logger: RunLogger, task: str, start: int) -> PointHook:
    """Log a stage's curve points, their steps counted from ``start``, the env steps before it."""
    def on_point(phase: str, point: dict[str, Any]) -> None:
        logger.scalars(start + point["steps"], {f"{phase}_success/{task}": point["success"],
                                                f"{phase}_return/{task}": point["return"]})
    return on_point


def _learn_stage(agent: MultiTaskSAC, config: TrainConfig, tasks: list[str], task: str,
                 opts: ExtendOptions, index: int, count: int, sizes: tuple[int, int, int],
                 on_point: PointHook) -> tuple[StageOutcome, int]:
    """Run `learn_task` with its scorer, SAC envs and progress bar, and close them after.

    Returns the outcome and the env steps spent on evaluations (CMA-ES rollouts are the
    search itself and count as learning steps).
    """
    capacity, batch, budget = sizes
    episodes = opts.eval_episodes or config.eval_episodes
    scorer = Scorer(task, config.env, config.seed, episodes, opts.seed + SCORE_SEED + index)
    learners: list[TaskLearner] = []

    def make_learner() -> TaskLearner:
        learners.append(TaskLearner(task, config.env, config.seed, capacity, batch,
                                    config.exploration_steps, opts.seed * 7919 + index))
        return learners[-1]

    label = f"[{index + 1}/{count}] {short_name(task)}"
    bar = tqdm(total=budget, unit="step", unit_scale=True, dynamic_ncols=True,
               disable=not opts.progress, file=sys.stderr, mininterval=1.0, desc=label)
    bar.desc = label  # a disabled bar drops it; the phase lines are prefixed with it
    try:
        outcome = learn_task(agent, tasks, replace(opts, seed=opts.seed + index), scorer,
                             make_learner, bar, on_point)
    finally:
        bar.total = bar.n  # a search that ends early ends the bar at 100%
        bar.close()
        scorer.close()
        for learner in learners:
            learner.close()
    cmaes_rollouts = outcome.found.steps if opts.search == "cmaes" else 0
    return outcome, scorer.env_steps - cmaes_rollouts


def extend(base: Base, new_tasks: list[str], out: Path, opts: ExtendOptions,
           references: dict[str, Curve] | None = None,
           reference_runs: dict[str, Path] | None = None) -> ExtensionRecord:
    """Learn ``new_tasks`` one after another and write the run folder ``out``.

    ``references`` are the new tasks' from-scratch curves, read from ``reference_runs``
    (recorded so that `resume` finds them). Returns the extension record (what
    ``extension.json`` holds).
    """
    prepare_out(out, base)
    np_rng = seed_everything(opts.seed)
    episodes = opts.eval_episodes or base.config.eval_episodes
    success, probe = success_table(base.agent, base.config, base.tasks, episodes)
    record = ExtensionRecord(
        base_checkpoint=portable_path(base.file), base_tasks=tuple(base.tasks),
        base_policy_floats=policy_floats(base.agent), new_tasks=tuple(new_tasks),
        options=asdict(opts),
        references={t: portable_path(r) for t, r in (reference_runs or {}).items()},
        eval_seed=EVAL_SEED,
        eval_distinct_episodes=distinct_episodes(episodes, base.config.env.goals,
                                                 base.config.eval_init_noise),
        stages=(),
        forgetting_matrix=ForgettingMatrix(
            tuple(base.tasks + new_tasks), ("base",),
            ((*map(float, success), *([None] * len(new_tasks))),)),
        metrics=None, forward_transfer=None, checkpoint=None, report=str(out / EXTENSION_FILE))
    with writing(out), run_logger(out, LogConfig(tensorboard=opts.tensorboard)) as logger:
        _log_success(logger, int(base.ckpt["env_steps"]), base.tasks, success,
                     int(base.agent.composition.shape[1]))
        return _stages(base, record, opts, references or {}, logger, np_rng, (success, probe))


def resume(out: Path, references: dict[str, Curve], reference_runs: dict[str, Path],
           progress: bool, tensorboard: bool) -> ExtensionRecord:
    """Continue the stages that ``out``'s report planned and did not finish, from the
    checkpoint of its last finished stage (its random streams included, so a resumed
    sequence learns as the uninterrupted one would have). The report's options are kept;
    ``reference_runs`` add to (or replace) the ones it recorded."""
    with writing(out):  # before the report is read: another process may be adding stages
        return _resume(out, references, reference_runs, progress, tensorboard)


def _resume(out: Path, references: dict[str, Curve], reference_runs: dict[str, Path],
            progress: bool, tensorboard: bool) -> ExtensionRecord:
    """`resume`, once ``out`` is locked."""
    file = out / EXTENSION_FILE
    if not file.exists():
        raise PacoError(f"--resume {out}: no {EXTENSION_FILE}; it is not a paco extend "
                        "run folder")
    record = read_record(file)
    opts = _recorded_options(out, record, progress, tensorboard)
    planned, done = list(record.new_tasks), [s.task for s in record.stages]
    if planned[:len(done)] != done:
        raise PacoError(f"--resume {out}: its stages {done} are not the start of its planned "
                        f"tasks {planned}")
    if len(done) == len(planned):
        raise PacoError(f"--resume {out}: every planned task is learned ({', '.join(planned)}); "
                        f"to add more, run `paco extend --checkpoint {out} --new-task TASK`")
    if not done:
        raise PacoError(f"--resume {out}: no stage finished, so nothing was saved to resume "
                        "from; start it again with a new --out")
    current = load_base(out)
    recorded = {t: recorded_path(r) for t, r in (record.references or {}).items()}
    for task, run in recorded.items():
        if task not in references and task in planned[len(done):]:
            if run.exists():
                references[task], reference_runs[task] = reference_curve(run)[1], run
            else:
                print(f"note: the reference of {task}, {run}, is gone; no forward transfer "
                      "for it", file=sys.stderr)
    record = replace(record, references={t: portable_path(r)
                                         for t, r in (recorded | reference_runs).items()},
                     report=str(out / EXTENSION_FILE))  # the folder may have moved since
    print(f"resuming {out}: {len(done)} of {len(planned)} stages done; next: "
          f"{planned[len(done)]}", flush=True)
    np_rng = np.random.default_rng()
    restore_rng(current.ckpt["rng"], np_rng)
    episodes = opts.eval_episodes or current.config.eval_episodes
    with torch.random.fork_rng():  # the tables draw nothing, but the streams stay as saved
        success, probe = success_table(current.agent, current.config, current.tasks, episodes)
    with run_logger(out, LogConfig(tensorboard=opts.tensorboard)) as logger:
        return _stages(current, record, opts, references, logger, np_rng, (success, probe))


def _recorded_options(out: Path, record: ExtensionRecord, progress: bool,
                      tensorboard: bool) -> ExtendOptions:
    """The options ``record`` was made with (its recipe and settings included), with this
    command's progress and TensorBoard choices; a report of an older paco whose options this
    one lacks is refused."""
    options = record.options | {"progress": progress, "tensorboard": tensorboard}
    options.setdefault("recipe", None)  # a report from before recipes records the settings
    if unknown := sorted(set(options) - {f.name for f in fields(ExtendOptions)}):
        raise PacoError(f"--resume {out}: its report was written by an older paco, with "
                        f"options this one no longer has ({', '.join(unknown)}); start the "
                        "remaining tasks with `paco extend --checkpoint` instead")
    try:
        return validate(ExtendOptions(**options))
    except PacoError as e:
        raise PacoError(f"--resume {out}: its recorded options do not hold: {e}") from None


def _stages(current: Base, record: ExtensionRecord, opts: ExtendOptions,
            references: dict[str, Curve], logger: RunLogger, np_rng: np.random.Generator,
            table: tuple[np.ndarray, torch.Tensor]) -> ExtensionRecord:
    """Learn the record's new tasks that have no stage yet, starting from ``current`` (the
    base, or the last finished stage's checkpoint) and its success ``table``; write the run
    folder after each stage."""
    out = Path(record.report).parent
    planned = list(record.new_tasks)
    agent, config, tasks = current.agent, current.config, current.tasks
    success, probe = table
    base_tasks = len(record.base_tasks)  # a stage's batch and buffer, as for the first one
    episodes = opts.eval_episodes or config.eval_episodes
    batch = max(1, config.agent.batch_size // base_tasks)
    budget = opts.budget
    capacity = max(1, min(replay_capacity(config, base_tasks), budget))
    env_steps, updates = int(current.ckpt["env_steps"]), int(current.ckpt["updates"])
    for i in range(len(record.stages), len(planned)):
        task = planned[i]
        start = time.time()
        k_before = int(agent.composition.shape[1])
        outcome, eval_steps = _learn_stage(agent, config, tasks, task, opts, i, len(planned),
                                           (capacity, batch, budget),
                                           _curve_logger(logger, task, env_steps))

        new_config = replace(config, env=replace(config.env, tasks=tuple(tasks + [task])),
                             agent=outcome.agent.cfg)
        after, next_probe = success_table(outcome.agent, new_config, tasks + [task], episodes)
        checks = _StageChecks(float(after[-1]),
                              _old_tasks_check(agent, outcome.agent, tasks, success, after, probe),
                              eval_steps, start)
        stage = _stage_record(task, outcome, opts, episodes, k_before,
                              record.eval_distinct_episodes, checks)
        if task in references and budget > 0:
            stage = replace(stage, transfer=_transfer(task, stage.curve, references[task], budget))
        record = _with_stage(record, stage, (*map(float, after), *([None] * (len(planned) - i - 1))),
                             bool(references))

        env_steps, updates = env_steps + outcome.steps, updates + outcome.updates
        agent, config, tasks, success, probe = (outcome.agent, new_config, tasks + [task],
                                                after, next_probe)
        _log_success(logger, env_steps, tasks, success, int(agent.composition.shape[1]))
        payload = checkpoint_payload(agent, config, list(config.env.tasks), env_steps, updates,
                                     np_rng)
        record = _write_run(out, payload, config, record)
    return record


def _with_stage(record: ExtensionRecord, stage: StageRecord, row: tuple[float | None, ...],
                has_references: bool) -> ExtensionRecord:
    """``record`` with a finished stage, its row of the forgetting matrix, the sequence's
    metrics, and (with references, or where the record had it) the transfer summary."""
    matrix = record.forgetting_matrix.with_row(stage.task, row)
    stages = (*record.stages, stage)
    metrics = sequence_metrics(list(matrix.tasks), list(matrix.stages), [list(r) for r in matrix.success])
    summary = (_transfer_summary(stages) if has_references or record.forward_transfer
               else record.forward_transfer)
    return replace(record, stages=stages, forgetting_matrix=matrix,
                   metrics=SequenceMetrics.from_json(metrics), forward_transfer=summary)
