"""The training loop: collect with one env per task, update, evaluate, checkpoint, resume.

What the run folder holds, and how it is read and written, is in `paco.run_folder`.
"""

from __future__ import annotations

import resource
import shutil
import signal
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from paco.agent import MASKED_STREAK_WARNING, MultiTaskSAC
from paco.buffer import TaskReplayBuffer
from paco.checkpoint import METRICS_FILE, first_non_finite, run_checkpoints
from paco.config import TrainConfig, replay_capacity, validate
from paco.envs import (
    ACTION_DIM,
    OBS_DIM,
    env_rng_state,
    make_vector_env,
    restore_env_rng_state,
    step_success,
    task_list,
    true_next_obs,
)
from paco.errors import PacoError
from paco.evaluate import Rollouts, evaluate_rollouts
from paco.fastpath import one_blas_thread
from paco.figures import composition_image
from paco.logger import RunLogger, check_wandb, run_logger
from paco.policy import agent_from_checkpoint
from paco.run_folder import (
    MetricsLog,
    checkpoint_payload,
    is_new_best,
    newest_valid_checkpoint,
    prepare_run_dir,
    read_best,
    read_run_config,
    restore_rng,
    save_best,
    save_step_checkpoint,
    seed_everything,
    to_cpu,
    weigh_resumed,
    write_run_config,
)

PHASES = ("act", "env", "store", "sample", "update", "log", "eval", "other")
"""The phases of the training loop that `PhaseClock` times (``log``: the training curves, each
update's statistics summed and each point sent)."""
EVAL_SEED_OFFSET = 1_000_003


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
    """
    run_dir = Path(run_dir)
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
    tasks = list(task_list(config.env))
    num_tasks = len(tasks)
    device = resolve_device(config.device)  # before the run folder: a bad device leaves none
    prepare_run_dir(run_dir, resume, overwrite)
    ckpt = newest_valid_checkpoint(run_dir) if resume else None
    if ckpt is not None and ckpt["env_steps"] >= config.total_steps:
        done = ckpt["env_steps"]
        if config.total_steps != saved.total_steps:
            raise PacoError(f"--steps {config.total_steps} is not above the {done} env steps "
                            f"{run_dir} has done")
        # Nothing to train (a run stopped after its last checkpoint, or resumed twice): report
        # the final evaluation it logged.
        print(f"{run_dir} is already finished at {done} env steps; pass --steps N with "
              f"N > {done} to train it further", file=sys.stderr)
        log = MetricsLog(run_dir / METRICS_FILE)
        log.load(done)
        weigh_resumed(run_dir, ckpt, log.rows, read_best(run_dir))
        last = log.rows[-1] if log.rows else {}
        success = np.array([float(last.get(f"success_{t}") or "nan") for t in tasks])
        return RunResult(run_dir, tasks, success, done, 0.0, agent_from_checkpoint(ckpt, run_dir))
    if progress:
        print(f"run folder: {run_dir}", file=sys.stderr)
    np_rng = seed_everything(config.seed)

    agent = MultiTaskSAC(config.agent, num_tasks, OBS_DIM, ACTION_DIM)
    buffer = TaskReplayBuffer(num_tasks, replay_capacity(config, num_tasks), OBS_DIM, ACTION_DIM,
                              device)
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
    record = write_run_config(run_dir, config, tasks, device)
    try:
        logger = run_logger(run_dir, config.log, record, resume_step=env_steps if resume else None)
    except PacoError:
        if not resume:  # a new run that cannot log leaves no folder: the same command runs again
            shutil.rmtree(run_dir, ignore_errors=True)
        raise
    agent.to(device)

    envs = make_vector_env(tasks, config.env, config.seed)
    eval_envs = make_vector_env(tasks, config.env, config.seed)
    per_task_batch = max(1, config.agent.batch_size // num_tasks)
    total_vsteps = -(-config.total_steps // num_tasks)
    vstep = env_steps // num_tasks
    fault_index = tasks.index(fault.task) if fault else None

    if ckpt is not None and "env_rng" in ckpt:
        # The checkpoint fell on an episode boundary: redo the same reset, exactly.
        restore_env_rng_state(envs, ckpt["env_rng"])
        obs, _ = envs.reset()
    else:  # a fresh run, or a stop mid-episode: start new, seeded episodes
        obs, _ = envs.reset(seed=[config.seed * 7919 + vstep + i for i in range(num_tasks)])
    pre_reset_env_rng: str | None = None
    stats = _StatsAccumulator(num_tasks, device)
    last_success = float(metrics.rows[-1]["mean_success"]) if metrics.rows else float("nan")
    bar = tqdm(total=total_vsteps * num_tasks, initial=env_steps, unit="step", unit_scale=True,
               dynamic_ncols=True, disable=not progress, file=sys.stderr, mininterval=1.0)
    bar.set_postfix_str(f"success={last_success:.2f}")
    start, timer_steps = time.time(), env_steps
    result = RunResult(run_dir, tasks, np.full(num_tasks, np.nan), env_steps, 0.0)

    def diverged(what: str) -> PacoError:
        kept = run_checkpoints(run_dir)
        last = f"; the last good checkpoint is {kept[-1]}" if kept else ""
        return PacoError(f"training diverged at {env_steps} env steps: {what}{last}")

    def checkpoint(score: float | None = None) -> None:
        """The step checkpoint, and best.ckpt too when an evaluation's ``score`` ties or beats
        the best so far (written second, so a kill between the two loses no best for good:
        see `weigh_resumed`)."""
        nonlocal best
        payload = checkpoint_payload(agent, config, tasks, env_steps, updates, np_rng)
        if config.save_buffer:
            payload["buffer"] = to_cpu(buffer.state_dict())
        if vstep % config.env.episode_length == 0 and pre_reset_env_rng is not None:
            payload["env_rng"] = pre_reset_env_rng
        bad = first_non_finite(payload)
        if bad:
            raise diverged(f"{bad} is NaN or Inf")
        save_step_checkpoint(run_dir, payload)
        if score is not None and is_new_best(score, best):
            best = save_best(run_dir, payload, score)

    curves = _Curves(logger, tasks, device,
                     draws_w=config.agent.network != "onehot")  # onehot W is the fixed identity
    clock = PhaseClock(sync=timings is not None and device.type == "cuda")
    interval, log_interval = _IntervalClock(clock, env_steps), _IntervalClock(clock, env_steps)
    with _StopFlag() as stop, one_blas_thread(), logger:
        while vstep < total_vsteps and stop.signum is None:
            if (vstep + 1) % config.env.episode_length == 0:
                pre_reset_env_rng = env_rng_state(envs)  # this step ends every episode
            if vstep < config.exploration_steps and config.warmup_actions == "uniform":
                actions = np_rng.uniform(-1.0, 1.0, (num_tasks, ACTION_DIM)).astype(np.float32)
            else:
                actions = agent.explore(obs, np_rng)
                if not np.isfinite(actions).all():  # stop before NaN actions reach MuJoCo
                    raise diverged("the actor's actions are NaN or Inf")
            clock.mark("act")
            next_obs, reward, terminated, truncated, info = envs.step(actions)
            clock.mark("env")
            buffer.add(obs=obs, action=actions, reward=reward,
                       next_obs=true_next_obs(next_obs, info), done=terminated)
            stats.add_train_success(step_success(info, num_tasks), terminated | truncated)
            clock.mark("store")
            obs = next_obs
            vstep += 1
            env_steps = vstep * num_tasks
            if vstep >= config.exploration_steps:
                scale = None
                if fault is not None and env_steps >= fault.at_step:
                    scale = torch.ones(num_tasks, device=device)
                    scale[fault_index] = fault.scale
                batch = buffer.sample(per_task_batch)
                clock.mark("sample")
                update = agent.update(batch, loss_scale=scale)
                stats.add_update(update)
                updates += 1
                clock.mark("update")
                curves.add(update)
                clock.mark("log")
            bar.update(num_tasks)
            if logger.enabled and (_crossed(env_steps, num_tasks, config.log.every)
                                   or vstep == total_vsteps):
                clock.mark("other")
                curves.point(env_steps, *log_interval.take(env_steps))
                clock.mark("log")
            if _crossed(env_steps, num_tasks, config.eval_every) or vstep == total_vsteps:
                clock.mark("other")
                bad = first_non_finite({"agent": agent.state_dict()})
                if bad:  # this update diverged: its actions must not reach MuJoCo
                    raise diverged(f"{bad} is NaN or Inf")
                rollouts = evaluate_rollouts(agent.eval_actions, eval_envs, config.eval_episodes,
                                             EVAL_SEED_OFFSET + config.seed * 7919 + vstep)
                success = rollouts.success
                elapsed = time.time() - start
                row = stats.row(env_steps, updates, tasks, success, agent,
                                (env_steps - timer_steps) / max(elapsed, 1e-9))
                metrics.append(row | interval.row(env_steps))
                _log_extremes(run_dir, row, tasks, config.agent.extreme_loss)
                curves.evaluation(env_steps, rollouts, agent)  # flushed before the checkpoint
                checkpoint(row["mean_success"])  # as metrics.csv has it, rounded
                result.success = success
                last_success = float(success.mean())
                bar.set_postfix_str(f"success={last_success:.2f}")
                clock.mark("eval")
            clock.mark("other")
        if stop.signum is not None:
            logger.flush()
            checkpoint()
            result.stopped_by_signal = stop.signum
    bar.close()
    envs.close()
    eval_envs.close()
    if timings is not None:
        timings.update(clock.totals)
    result.env_steps = env_steps
    result.agent = agent
    result.wall_time = time.time() - start
    return result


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
