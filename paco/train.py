"""The training loop: collect with one env per task, update, evaluate, checkpoint, resume.

`train` checks what it is asked to do and hands the run to a `_Trainer`, whose loop reads as
its phases: start (or resume), then per vector step collect, learn, the training curves'
point, and evaluate and checkpoint. Its checkpoints (saving, the best so far, resuming) are
`paco.checkpoint`'s; config.json and metrics.csv are `paco.run_folder`'s.
"""

from __future__ import annotations

import resource
import shutil
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from paco.agent import MASKED_STREAK_WARNING, MultiTaskSAC
from paco.buffer import TaskReplayBuffer
from paco.checkpoint import (
    agent_from_checkpoint,
    checkpoint_payload,
    first_non_finite,
    is_new_best,
    newest_valid_checkpoint,
    read_best,
    run_checkpoints,
    save_best,
    save_step_checkpoint,
    to_cpu,
    weigh_resumed,
)
from paco.config import TrainConfig, replay_capacity, validate
from paco.envs import (
    ACTION_DIM,
    OBS_DIM,
    env_rng_state,
    make_vector_env,
    restore_env_rng_state,
    step_success,
    task_list,
)
from paco.errors import PacoError
from paco.evaluate import Rollouts, evaluate_planned, training_plan
from paco.fastpath import one_blas_thread
from paco.figures import composition_image
from paco.logger import RunLogger, check_wandb, run_logger
from paco.nn import NETWORKS
from paco.replay_loop import ReplayLoop
from paco.rng import restore_rng, seed_everything
from paco.run_folder import (
    METRICS_FILE,
    MetricsLog,
    prepare_run_dir,
    read_run_config,
    write_run_config,
    writing,
)

PHASES = ("act", "env", "store", "sample", "update", "log", "eval", "other")
"""The phases of the training loop that `PhaseClock` times (``log``: the training curves, each
update's statistics summed and each point sent)."""


def resolve_device(name: str) -> torch.device:
    """``auto`` (a GPU if torch sees one), ``cpu``, ``cuda`` or ``cuda:N``."""
    if not (name in ("auto", "cpu", "cuda") or name.startswith("cuda:")):
        raise PacoError(f"--device must be auto, cpu or cuda (or cuda:N), got {name!r}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise PacoError("--device cuda was asked for, but torch sees no CUDA GPU; use --device cpu")
    return torch.device(name)


@dataclass
class FaultInjection:
    """Multiply one task's critic loss by ``scale`` from ``at_step`` env steps on (for tests)."""

    task: str
    at_step: int
    scale: float


@dataclass
class RunResult:
    run_dir: Path
    tasks: list[str]
    success: np.ndarray
    env_steps: int
    wall_time: float
    agent: MultiTaskSAC | None = None
    stopped_by_signal: int | None = None
    mean_return: np.ndarray | None = None
    """The final evaluation's mean return per task (None for a run that logged none)."""
    distinct: int | None = None
    """How many distinct episodes per task stand behind the final evaluation."""


class _StopFlag:
    """SIGINT/SIGTERM ask the loop to checkpoint and stop; a second Ctrl-C exits at once."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _StopFlag:
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)

    def _handle(self, signum: int, frame: object) -> None:
        if self.signum is not None:
            print("\ninterrupted again: exiting now without a checkpoint", file=sys.stderr)
            raise SystemExit(128 + signum)
        self.signum = signum
        print(f"\n{signal.Signals(signum).name}: writing a checkpoint, then stopping "
              "(press Ctrl-C again to exit at once)", file=sys.stderr)


def train(
    config: TrainConfig | None,
    run_dir: Path,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    fault: FaultInjection | None = None,
    timings: dict[str, float] | None = None,
) -> RunResult:
    """Train (or resume) a run and return its final per-task evaluation.

    ``timings``, if given, receives the wall seconds spent in each phase of the loop (see
    `PhaseClock`, which then synchronises a GPU at each phase).

    On resume, ``config`` may be None (use the run's saved config) or the saved config with
    a larger ``total_steps``, to train a finished run further, and other logging settings
    (``config.log``).

    The run folder is locked while it is written (`paco.run_folder.writing`): another process
    that would write it meanwhile is refused.
    """
    run_dir = Path(run_dir)
    config, saved = _run_config(config, run_dir, resume)
    tasks = list(task_list(config.env))
    device = resolve_device(config.device)  # before the run folder: a bad device leaves none
    with writing(run_dir):  # one process at a time writes a run folder
        prepare_run_dir(run_dir, resume, overwrite)
        ckpt = newest_valid_checkpoint(run_dir) if resume else None
        if ckpt is not None and ckpt["env_steps"] >= config.total_steps:
            return _finished_run(run_dir, config, saved, ckpt, tasks)
        trainer = _Trainer(config, run_dir, tasks, device, ckpt, resume, progress=progress,
                           fault=fault, timings=timings)
        return trainer.run()


def _run_config(config: TrainConfig | None, run_dir: Path,
                resume: bool) -> tuple[TrainConfig, TrainConfig | None]:
    """The validated config a run trains with, and (on resume) the one its folder saved."""
    saved = None
    if resume:
        saved = read_run_config(run_dir)
        if config is not None and (replace(config, total_steps=0, log=saved.log)
                                   != replace(saved, total_steps=0)):
            raise PacoError("a resumed run keeps its config; only --steps may change")
        config = config or saved
    if config is None:
        raise PacoError("train() needs a config for a new run")
    config = validate(config)
    if config.log.wandb:
        check_wandb()
    return config, saved


def _finished_run(run_dir: Path, config: TrainConfig, saved: TrainConfig | None,
                  ckpt: dict[str, Any], tasks: list[str]) -> RunResult:
    """Nothing to train (a run stopped after its last checkpoint, or resumed twice): report
    the final evaluation it logged."""
    done = ckpt["env_steps"]
    if config.total_steps != saved.total_steps:
        raise PacoError(f"--steps {config.total_steps} is not above the {done} env steps "
                        f"{run_dir} has done")
    print(f"{run_dir} is already finished at {done} env steps; pass --steps N with "
          f"N > {done} to train it further", file=sys.stderr)
    log = MetricsLog(run_dir / METRICS_FILE)
    log.load(done)
    weigh_resumed(run_dir, ckpt, log.rows, read_best(run_dir))
    last = log.rows[-1] if log.rows else {}
    success = np.array([float(last.get(f"success_{t}") or "nan") for t in tasks])
    returns = None
    if all(last.get(f"return_{t}") for t in tasks):
        returns = np.array([float(last[f"return_{t}"]) for t in tasks])
    distinct = int(last["eval_distinct_episodes"]) if last.get("eval_distinct_episodes") else None
    return RunResult(run_dir, tasks, success, done, 0.0, agent_from_checkpoint(ckpt, run_dir),
                     mean_return=returns, distinct=distinct)


class _Trainer:
    """One run of the training loop, from its start (or resume) to its last checkpoint.

    `__init__` builds everything the run works with; `run` reads as the loop's phases, in the
    order the work happens; each phase keeps its own timing marks (`PhaseClock`) and its own
    checks that training has not diverged.
    """

    def __init__(self, config: TrainConfig, run_dir: Path, tasks: list[str],
                 device: torch.device, ckpt: dict[str, Any] | None, resume: bool, *,
                 progress: bool, fault: FaultInjection | None,
                 timings: dict[str, float] | None) -> None:
        """Seed, build the agent and the replay buffer, restore ``ckpt`` if there is one, write
        config.json, open the logger and the envs, and start the clocks."""
        self.config, self.run_dir, self.tasks, self.device = config, run_dir, tasks, device
        self.num_tasks = num_tasks = len(tasks)
        self.progress, self.fault, self.timings = progress, fault, timings
        if progress:
            print(f"run folder: {run_dir}", file=sys.stderr)
        self.np_rng = seed_everything(config.seed)
        start = _starting_point(config, run_dir, tasks, device, ckpt, resume, self.np_rng)
        self.agent, self.buffer, self.metrics = start.agent, start.buffer, start.metrics
        self.env_steps, self.updates, self.best = start.env_steps, start.updates, start.best
        self.logger = _open_logger(run_dir, config, tasks, device,
                                   self.env_steps if resume else None)
        self.agent.to(device)
        self.envs = make_vector_env(tasks, config.env, config.seed)
        self.eval_envs = make_vector_env(tasks, config.env, config.seed, planned=True)
        self.per_task_batch = max(1, config.agent.batch_size // num_tasks)
        self.total_vsteps = -(-config.total_steps // num_tasks)
        self.vstep = self.env_steps // num_tasks
        self.fault_index = tasks.index(fault.task) if fault else None
        first_obs = _first_observations(self.envs, ckpt, config.seed, self.vstep)
        self.pre_reset_env_rng: str | None = None
        self.learning_starts = _learning_starts(config.exploration_steps, run_dir, ckpt,
                                                self.vstep)
        self.stopped_by_signal: int | None = None
        self.stats = _StatsAccumulator(num_tasks, device)
        self.bar = _progress_bar(self.total_vsteps * num_tasks, self.env_steps,
                                 self.metrics.rows, progress)
        self.start_time, self.timer_steps = time.time(), self.env_steps
        self.success = np.full(num_tasks, np.nan)
        self.mean_return: np.ndarray | None = None
        self.distinct: int | None = None
        self.curves = _Curves(self.logger, tasks, device,
                              draws_w=NETWORKS[config.agent.network].learned_w)
        self.clock = PhaseClock(sync=timings is not None and device.type == "cuda")
        self.projection = _Projection(config.total_steps)
        self.interval = _IntervalClock(self.clock, self.env_steps)
        self.log_interval = _IntervalClock(self.clock, self.env_steps)
        self.loop = ReplayLoop(self.envs, self.buffer, first_obs, self.clock.mark)

    def run(self) -> RunResult:
        """Step until the run's last env step or a signal; a signal writes a checkpoint before
        the run stops."""
        with _StopFlag() as stop, one_blas_thread(), self.logger:
            while self.vstep < self.total_vsteps and stop.signum is None:
                if self.config.overlap_collection:
                    self.collect(beside=self.learn if self._update_beside_due() else None)
                else:
                    self.collect()
                    if self.vstep >= self.learning_starts:
                        self.learn()
                self.bar.update(self.num_tasks)
                if self._curve_point_due():
                    self.log_curves()
                if self._evaluation_due():
                    self.evaluate_and_checkpoint()
                self.clock.mark("other")
            if stop.signum is not None:
                self.stop(stop.signum)
        return self.finish()

    # collect

    def collect(self, beside: Callable[[], object] | None = None) -> None:
        """One env step of every task: act, step the envs (while ``beside`` runs, if given),
        store the transitions."""
        if (self.vstep + 1) % self.config.env.episode_length == 0:
            self.pre_reset_env_rng = env_rng_state(self.envs)  # this step ends every episode
        actions = self._act()
        self.clock.mark("act")
        terminated, truncated, info = self.loop.collect(actions, beside)
        self.stats.add_train_success(step_success(info, self.num_tasks), terminated | truncated)
        self.clock.mark("store")
        self.vstep += 1
        self.env_steps = self.vstep * self.num_tasks

    def _act(self) -> np.ndarray:
        """Uniform actions while exploring (if the config says so), else the actor's."""
        config = self.config
        if self.vstep < config.exploration_steps and config.warmup_actions == "uniform":
            return self.np_rng.uniform(-1.0, 1.0, (self.num_tasks, ACTION_DIM)).astype(np.float32)
        actions = self.agent.explore(self.loop.obs, self.np_rng)
        if not np.isfinite(actions).all():  # stop before NaN actions reach MuJoCo
            raise self._diverged("the actor's actions are NaN or Inf")
        return actions

    # learn

    def _update_beside_due(self) -> bool:
        """With ``overlap_collection``: whether the vector step about to be taken has an update
        beside it, on the steps before it (as many updates as without overlap, less one where
        learning starts at step 0 and there is no step before)."""
        return self.vstep + 1 >= self.learning_starts and self.buffer.size > 0

    def learn(self) -> None:
        """One update on a batch drawn from every task's replay."""
        update = self.loop.learn(self.agent, self.per_task_batch, self._fault_scale())
        self.stats.add_update(update)
        self.updates += 1
        self.clock.mark("update")
        self.curves.add(update)
        self.clock.mark("log")
        self.projection.update_done(self.env_steps)

    def _fault_scale(self) -> torch.Tensor | None:
        """The per-task critic-loss scale of the `FaultInjection`, once its step is reached."""
        fault = self.fault
        if fault is None or self.env_steps < fault.at_step:
            return None
        scale = torch.ones(self.num_tasks, device=self.device)
        scale[self.fault_index] = fault.scale
        return scale

    # the training curves

    def _curve_point_due(self) -> bool:
        return self.logger.enabled and (
            _crossed(self.env_steps, self.num_tasks, self.config.log.every)
            or self.vstep == self.total_vsteps)

    def log_curves(self) -> None:
        """One point of the training curves (timed as ``log``)."""
        self.clock.mark("other")
        self.curves.point(self.env_steps, *self.log_interval.take(self.env_steps))
        self.clock.mark("log")

    # evaluate and checkpoint

    def _evaluation_due(self) -> bool:
        return (_crossed(self.env_steps, self.num_tasks, self.config.eval_every)
                or self.vstep == self.total_vsteps)

    def evaluate_and_checkpoint(self) -> None:
        """Evaluate, then checkpoint on the evaluation's score (timed as ``eval``)."""
        self.clock.mark("other")
        rollouts, row = self.evaluate()
        self.checkpoint(row["mean_success"])  # as metrics.csv has it, rounded
        self.success, self.mean_return, self.distinct = (rollouts.success, rollouts.mean_return,
                                                         rollouts.distinct)
        self.bar.set_postfix_str(f"success={float(rollouts.success.mean()):.2f}")
        self.clock.mark("eval")

    def evaluate(self) -> tuple[Rollouts, dict[str, Any]]:
        """Evaluate the agent on every task; append the metrics row, report the tasks whose
        losses were extreme, and send the curves' evaluation point."""
        config, env_steps = self.config, self.env_steps
        # this update diverged: its actions must not reach MuJoCo
        self._check_finite({"agent": self.agent.state_dict()})
        plan = training_plan(config.seed, env_steps, config.eval_episodes, config.env.goals,
                             config.eval_init_noise)
        rollouts = evaluate_planned(self.agent.eval_actions, self.eval_envs, plan)
        elapsed = time.time() - self.start_time
        row = self.stats.row(env_steps, self.updates, self.tasks, rollouts.success, self.agent,
                             (env_steps - self.timer_steps) / max(elapsed, 1e-9))
        row |= {f"return_{t}": round(float(r), 3)
                for t, r in zip(self.tasks, rollouts.mean_return, strict=True)}
        row["eval_distinct_episodes"] = rollouts.distinct
        self.metrics.append(row | self.interval.row(env_steps))
        _log_extremes(self.run_dir, row, self.tasks, config.agent.extreme_loss)
        self.curves.evaluation(env_steps, rollouts, self.agent)  # flushed before the checkpoint
        return rollouts, row

    def checkpoint(self, score: float | None = None) -> None:
        """The step checkpoint, and best.ckpt too when an evaluation's ``score`` ties or beats
        the best so far (written second, so a kill between the two loses no best for good:
        see `weigh_resumed`)."""
        payload = checkpoint_payload(self.agent, self.config, self.tasks, self.env_steps,
                                     self.updates, self.np_rng)
        if self.config.save_buffer:
            payload["buffer"] = to_cpu(self.buffer.state_dict())
        if (self.vstep % self.config.env.episode_length == 0
                and self.pre_reset_env_rng is not None):
            payload["env_rng"] = self.pre_reset_env_rng
        self._check_finite(payload)
        save_step_checkpoint(self.run_dir, payload)
        if score is not None and is_new_best(score, self.best):
            self.best = save_best(self.run_dir, payload, score)

    # the end

    def stop(self, signum: int) -> None:
        """A signal asked the run to stop: flush the curves and write a checkpoint."""
        self.logger.flush()
        self.checkpoint()
        self.stopped_by_signal = signum

    def finish(self) -> RunResult:
        """Close the progress bar and the envs; hand over the timings and the result."""
        self.bar.close()
        self.loop.close()
        self.eval_envs.close()
        if self.timings is not None:
            self.timings.update(self.clock.totals)
        return RunResult(self.run_dir, self.tasks, self.success, self.env_steps,
                         time.time() - self.start_time, self.agent, self.stopped_by_signal,
                         self.mean_return, self.distinct)

    def _check_finite(self, obj: Any) -> None:
        bad = first_non_finite(obj)
        if bad:
            raise self._diverged(f"{bad} is NaN or Inf")

    def _diverged(self, what: str) -> PacoError:
        kept = run_checkpoints(self.run_dir)
        last = f"; the last good checkpoint is {kept[-1]}" if kept else ""
        return PacoError(f"training diverged at {self.env_steps} env steps: {what}{last}")


@dataclass(frozen=True)
class _StartingPoint:
    """What a run starts from: a new agent and an empty buffer, or a checkpoint's."""

    agent: MultiTaskSAC
    buffer: TaskReplayBuffer
    metrics: MetricsLog
    env_steps: int
    updates: int
    best: dict[str, Any] | None
    """The best checkpoint's record so far (`paco.checkpoint.read_best`), None for a new run."""


def _starting_point(config: TrainConfig, run_dir: Path, tasks: list[str], device: torch.device,
                    ckpt: dict[str, Any] | None, resume: bool,
                    np_rng: np.random.Generator) -> _StartingPoint:
    """A new agent and replay buffer; with ``ckpt``, the agent, the step counts, the random
    streams, the buffer (if it was saved) and the metrics rows of the checkpoint a run
    resumes from."""
    num_tasks = len(tasks)
    agent = MultiTaskSAC(config.agent, num_tasks, OBS_DIM, ACTION_DIM)
    buffer = TaskReplayBuffer(num_tasks, replay_capacity(config, num_tasks), OBS_DIM,
                              ACTION_DIM, device)
    metrics = MetricsLog(run_dir / METRICS_FILE)
    env_steps = updates = 0
    if ckpt is not None:
        agent = agent_from_checkpoint(ckpt, run_dir, device)
        env_steps, updates = ckpt["env_steps"], ckpt["updates"]
        restore_rng(ckpt["rng"], np_rng)
        if "buffer" in ckpt:
            buffer.load_state_dict(ckpt["buffer"])
        metrics.load(env_steps)
        print(f"resuming {run_dir} at {env_steps} env steps", file=sys.stderr)
    elif resume:
        print(f"no valid checkpoint in {run_dir}; starting it from step 0", file=sys.stderr)
        metrics.load(0)
    best = read_best(run_dir) if resume else None
    if ckpt is not None:
        best = weigh_resumed(run_dir, ckpt, metrics.rows, best)
    return _StartingPoint(agent, buffer, metrics, env_steps, updates, best)


def _open_logger(run_dir: Path, config: TrainConfig, tasks: list[str], device: torch.device,
                 resume_step: int | None) -> RunLogger:
    """Write config.json, then open the run's logger (TensorBoard, W&B); ``resume_step``: the
    env steps a resumed run starts from, None for a new run."""
    record = write_run_config(run_dir, config, tasks, device)
    try:
        return run_logger(run_dir, config.log, record, resume_step=resume_step)
    except PacoError:
        if resume_step is None:  # a new run that cannot log leaves no folder: the same command runs again
            shutil.rmtree(run_dir, ignore_errors=True)
        raise


def _first_observations(envs: gym.vector.VectorEnv, ckpt: dict[str, Any] | None, seed: int,
                        vstep: int) -> np.ndarray:
    """The training envs' first observations (a resume on an episode boundary redoes the
    reset it saved)."""
    if ckpt is not None and "env_rng" in ckpt:
        # The checkpoint fell on an episode boundary: redo the same reset, exactly.
        restore_env_rng_state(envs, ckpt["env_rng"])
        first_obs, _ = envs.reset()
    else:  # a fresh run, or a stop mid-episode: start new, seeded episodes
        first_obs, _ = envs.reset(seed=[seed * 7919 + vstep + i for i in range(envs.num_envs)])
    return first_obs


def _learning_starts(explore: int, run_dir: Path, ckpt: dict[str, Any] | None, vstep: int) -> int:
    """The vector step of the first update: after the ``explore`` steps, and on a resume from
    a checkpoint without its replay buffer, after as many steps again of the current policy,
    so that updates never sample an almost empty buffer."""
    if ckpt is None or "buffer" in ckpt or vstep < explore:
        return explore
    print(f"{run_dir}: the checkpoint holds no replay buffer; refilling it with "
          f"{explore} env steps per task of the current policy before updates resume",
          file=sys.stderr)
    return vstep + explore


def _progress_bar(total: int, initial: int, rows: list[dict[str, Any]], progress: bool) -> tqdm:
    """The progress bar, showing the last evaluation's mean success of ``rows`` (metrics.csv)."""
    last_success = float(rows[-1]["mean_success"]) if rows else float("nan")
    bar = tqdm(total=total, initial=initial, unit="step", unit_scale=True, dynamic_ncols=True,
               disable=not progress, file=sys.stderr, mininterval=1.0)
    bar.set_postfix_str(f"success={last_success:.2f}")
    return bar


class _Projection:
    """Once the first `UPDATES` updates are timed, says how long the rest of a long run takes
    on this machine (the progress bar's ETA is meaningless before updates start)."""

    UPDATES = 200
    LONG = 3600.0
    """Runs projected to take less than this many seconds are not told about."""

    def __init__(self, total_steps: int) -> None:
        self.total_steps = total_steps
        self.seen = 0
        self.start: tuple[float, int] | None = None

    def update_done(self, env_steps: int) -> None:
        self.seen += 1
        if self.seen == 1:
            self.start = (time.perf_counter(), env_steps)
        elif self.seen == self.UPDATES + 1:
            started, steps0 = self.start
            rate = (env_steps - steps0) / max(time.perf_counter() - started, 1e-9)
            left = (self.total_steps - env_steps) / rate
            if left > self.LONG:
                tqdm.write(f"paco train: {rate:,.0f} env steps/s here once updating: the "
                           f"{self.total_steps - env_steps:,} env steps left take about "
                           f"{_duration(left)} on this machine (Ctrl-C stops it with a "
                           "checkpoint; --resume continues it)", file=sys.stderr)


def _duration(seconds: float) -> str:
    hours = seconds / 3600
    return f"{hours / 24:.1f} days" if hours >= 48 else f"{hours:.1f} h"


class PhaseClock:
    """Adds the wall time since the previous mark to ``totals[name]``.

    Every run keeps it (a clock read per phase costs well under 1 % of a step), so that
    ``metrics.csv`` shows where each interval's time went. On CUDA, kernels are queued, so a
    phase's time may show in a later one, unless ``sync`` (what ``paco bench`` asks for)
    synchronises at each mark, which costs speed.
    """

    def __init__(self, sync: bool = False) -> None:
        self.totals: dict[str, float] = dict.fromkeys(PHASES, 0.0)
        self.sync = sync
        self.last = time.perf_counter()

    def mark(self, name: str) -> None:
        if self.sync:
            torch.cuda.synchronize()
        now = time.perf_counter()
        self.totals[name] += now - self.last
        self.last = now


class _IntervalClock:
    """What ``metrics.csv`` says of the interval since the previous evaluation: env steps/s
    over its training, the seconds of each training phase (evaluations and checkpoints left
    out), and the process's peak memory, so that a run which slows down shows where and when.
    The training curves keep one of their own, for the interval since their last point."""

    def __init__(self, clock: PhaseClock, env_steps: int) -> None:
        self.clock = clock
        self.env_steps = env_steps
        self.totals = dict(clock.totals)

    def take(self, env_steps: int) -> tuple[float, dict[str, float]]:
        """Env steps per second of training time since the previous take, and the seconds of
        each training phase; the next interval starts here."""
        spent = {p: self.clock.totals[p] - self.totals[p] for p in PHASES if p != "eval"}
        speed = (env_steps - self.env_steps) / max(sum(spent.values()), 1e-9)
        self.env_steps, self.totals = env_steps, dict(self.clock.totals)
        return speed, spent

    def row(self, env_steps: int) -> dict[str, Any]:
        speed, spent = self.take(env_steps)
        row: dict[str, Any] = {"interval_steps_per_s": round(speed, 2)}
        row |= {f"seconds_{p}": round(v, 3) for p, v in spent.items()}
        row["peak_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
        return row


def _crossed(env_steps: int, step_size: int, every: int) -> bool:
    """Whether the vector step that just ended, ``step_size`` env steps, crossed a multiple of
    ``every``."""
    return env_steps // every > (env_steps - step_size) // every


CURVE_STATS = ("critic_loss", "actor_loss", "alpha", "entropy", "q_mean", "extreme", "w_reset")
"""The update statistics (`MultiTaskSAC.update`) that the training curves show per task, as
means over the updates since the previous point; the last two as counts."""
COUNTED = ("extreme", "w_reset")


class _Curves:
    """The training curves of a run, sent to its `RunLogger`: update statistics summed on the
    device between points and read once at each point, every evaluation's success and return,
    and W (if ``draws_w``). With no sink, nothing is summed or drawn."""

    def __init__(self, logger: RunLogger, tasks: list[str], device: torch.device,
                 draws_w: bool) -> None:
        self.logger = logger
        self.tasks = tasks
        self.sums = torch.zeros(len(CURVE_STATS), len(tasks), device=device)
        self.n = 0
        self.draws_w = draws_w and logger.enabled
        if self.draws_w:  # matplotlib and its fonts load now (0.8 s), before the clocks start
            composition_image(tasks, np.zeros((len(tasks), 1)), "")

    def add(self, stats: dict[str, torch.Tensor]) -> None:
        """One update's statistics (no host sync); NaN and Inf count as 0, as in metrics.csv."""
        if self.logger.enabled:
            row = torch.stack([stats[k].float() for k in CURVE_STATS])
            self.sums += torch.nan_to_num(row, nan=0.0, posinf=0.0, neginf=0.0)
            self.n += 1

    def point(self, env_steps: int, speed: float, spent: dict[str, float]) -> None:
        """One point of every curve: the statistics since the previous point, the env steps
        per second of training time since then (``speed``), and the mean time of an update
        (from ``spent``, the seconds per phase; launch time on a GPU)."""
        values = {"perf/env_steps_per_s": speed}
        if self.n:
            values["perf/update_ms"] = 1e3 * spent["update"] / self.n
            for name, sums in zip(CURVE_STATS, self.sums.cpu().numpy(), strict=True):
                per_task = sums if name in COUNTED else sums / self.n
                values |= {f"{name}/{t}": float(v) for t, v in zip(self.tasks, per_task, strict=True)}
            self.sums.zero_()
            self.n = 0
        self.logger.scalars(env_steps, values)

    def evaluation(self, env_steps: int, rollouts: Rollouts, agent: MultiTaskSAC) -> None:
        """An evaluation's success and return per task and their means, W as a picture and
        each task's w as a histogram; then everything is flushed."""
        if not self.logger.enabled:
            return
        values = {"success/mean": float(rollouts.success.mean()),
                  "return/mean": float(rollouts.mean_return.mean())}
        for t, s, r in zip(self.tasks, rollouts.success, rollouts.mean_return, strict=True):
            values |= {f"success/{t}": float(s), f"return/{t}": float(r)}
        self.logger.scalars(env_steps, values)
        if self.draws_w:
            w = agent.composition.detach().cpu().numpy()
            self.logger.image("W", env_steps,
                              composition_image(self.tasks, w, f"W at {env_steps} env steps"))
            for t, row in zip(self.tasks, w, strict=True):
                self.logger.histogram(f"w/{t}", env_steps, row)
        self.logger.flush()


def _log_extremes(run_dir: Path, row: dict[str, Any], tasks: list[str], extreme_loss: str) -> None:
    """Say which tasks' losses passed ε since the last evaluation, and which were masked on
    `MASKED_STREAK_WARNING` or more updates in a row, on stderr and in events.log."""
    action = {"mask_reset": "masked, w reset", "mask": "masked"}.get(extreme_loss, "not masked")
    lines = [
        f"env step {row['env_steps']}: {task} loss exceeded the extreme-loss threshold in "
        f"{row[f'extreme_{task}']} updates since the last evaluation ({action})"
        for task in tasks if row[f"extreme_{task}"]
    ]
    if extreme_loss != "off":
        lines += [
            f"env step {row['env_steps']}: warning: {task} was masked on "
            f"{row[f'masked_streak_{task}']} consecutive updates: it is not learning"
            for task in tasks if row[f"masked_streak_{task}"] >= MASKED_STREAK_WARNING
        ]
    if lines:
        with open(run_dir / "events.log", "a") as f:
            f.write("".join(line + "\n" for line in lines))
        for line in lines:
            tqdm.write(line, file=sys.stderr)


class _StatsAccumulator:
    """Running sums of update statistics kept on the device, read once per evaluation."""

    def __init__(self, num_tasks: int, device: torch.device) -> None:
        self.num_tasks = num_tasks
        self.device = device
        self._reset()

    def _reset(self) -> None:
        z = torch.zeros(self.num_tasks, device=self.device)
        self.critic, self.actor, self.alpha, self.extreme = z.clone(), z.clone(), z.clone(), z.clone()
        self.n = 0
        self.episodes = np.zeros(self.num_tasks)
        self.solved = np.zeros(self.num_tasks)
        self._running = np.zeros(self.num_tasks, dtype=bool)

    def add_update(self, s: dict[str, torch.Tensor]) -> None:
        self.critic += torch.nan_to_num(s["critic_loss"], nan=0.0, posinf=0.0)
        self.actor += torch.nan_to_num(s["actor_loss"], nan=0.0, posinf=0.0)
        self.alpha += s["alpha"]
        self.extreme += s["extreme"]
        self.n += 1

    def add_train_success(self, success: np.ndarray, ended: np.ndarray) -> None:
        self._running |= success
        self.solved += self._running & ended
        self.episodes += ended
        self._running &= ~ended

    def row(self, env_steps: int, updates: int, tasks: list[str], success: np.ndarray,
            agent: MultiTaskSAC, steps_per_s: float) -> dict[str, Any]:
        n = max(self.n, 1)
        critic, actor, alpha = (x.cpu().numpy() / n for x in (self.critic, self.actor, self.alpha))
        extreme = self.extreme.cpu().numpy().astype(int)
        total_extreme = agent.extreme_counts.cpu().numpy()
        train_success = float(self.solved.sum() / max(self.episodes.sum(), 1))
        row: dict[str, Any] = {
            "env_steps": env_steps,
            "updates": updates,
            "mean_success": round(float(success.mean()), 6),
        }
        row |= {f"success_{t}": round(float(s), 6) for t, s in zip(tasks, success, strict=True)}
        row |= {
            "train_success": round(train_success, 6),
            "critic_loss": float(critic.mean()),
            "actor_loss": float(actor.mean()),
            "alpha_mean": float(alpha.mean()),
        }
        row |= {f"critic_loss_{t}": float(c) for t, c in zip(tasks, critic, strict=True)}
        row |= {f"alpha_{t}": float(a) for t, a in zip(tasks, alpha, strict=True)}
        row |= {f"extreme_{t}": int(e) for t, e in zip(tasks, extreme, strict=True)}
        streak = agent.longest_extreme_streak.cpu().numpy()
        agent.longest_extreme_streak.copy_(agent.extreme_streak)  # the next interval's start
        row |= {f"masked_streak_{t}": int(n) for t, n in zip(tasks, streak, strict=True)}
        row |= {"extreme_total": int(total_extreme.sum()), "steps_per_s": round(steps_per_s, 2)}
        self._reset()
        return row
