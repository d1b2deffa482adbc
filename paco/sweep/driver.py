"""The sweep folder and its index, and the loop that runs, follows and retries the trials."""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import io
import json
import signal
import sys
import time
from pathlib import Path
from typing import IO, Any, Protocol

from tqdm import tqdm

from paco.commands.train import parse_fault, train_config_from_args
from paco.config import TrainConfig, variant_name
from paco.errors import PacoError
from paco.run_folder import atomic_write_json
from paco.sweep.grid import Trial, grid, parse_seeds, parse_variants, plan
from paco.sweep.runner import Job, last_metrics
from paco.task_names import short_name, task_list

INDEX = "sweep.json"
FORMAT = 1
POLL_SECONDS = 2.0


class Runner(Protocol):
    """Runs jobs somewhere and reports each one's outcome (runner.py has the two kinds)."""

    def submit(self, job: Job) -> None: ...
    def poll(self, timeout: float) -> list[tuple[str, dict[str, Any] | BaseException]]: ...
    def stop(self) -> None: ...
    def close(self) -> None: ...


class Sweep:
    """A sweep folder: its trials and ``sweep.json``, which only this process writes."""

    def __init__(self, root: Path, meta: dict[str, Any], trials: list[Trial]) -> None:
        self.root = Path(root).absolute()
        self.meta = meta
        self.trials = trials
        self._lock: IO[str] | None = None

    @classmethod
    def load(cls, root: Path) -> Sweep:
        """The sweep recorded in ``root/sweep.json``."""
        path = Path(root) / INDEX
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise PacoError(f"cannot resume: {root} is not a sweep folder (no {INDEX})") from None
        except (OSError, json.JSONDecodeError) as e:
            raise PacoError(f"cannot read {path}: {e}") from None
        if data.get("format") != FORMAT:
            raise PacoError(f"{path} has format {data.get('format')!r}; this paco reads {FORMAT}")
        trials = [Trial.from_json(t) for t in data.pop("trials")]
        data.pop("summary", None)
        return cls(root, data, trials)

    def open(self, runner_info: dict[str, Any]) -> None:
        """Create the folder if new, take its lock, and write the index."""
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = open(self.root / ".lock", "w")  # noqa: SIM115 (held until exit)
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise PacoError(f"sweep folder {self.root} is in use by another paco sweep") from None
        self.meta["runner"] = runner_info
        self.save()

    def save(self) -> None:
        """Write ``sweep.json`` atomically, with a count of trials per state."""
        states = [t.state for t in self.trials]
        atomic_write_json(self.root / INDEX, {
            **self.meta,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "summary": {s: states.count(s) for s in dict.fromkeys(states)},
            "trials": [t.to_json() for t in self.trials],
        })

    def job(self, trial: Trial) -> Job:
        """What a runner needs to run ``trial``: its args, run folder and log, as paths here."""
        return (trial.name, trial.args, str(self.root / trial.name),
                str(self.root / f"{trial.name}.log"))


def new_sweep(out: Path, given: list[str], recipe: str | None, scale: float | None,
              variants_text: str | None, seeds_text: str | None,
              train_parser: argparse.ArgumentParser) -> Sweep:
    """The trials of a new sweep, each checked the way ``paco train`` checks its options."""
    if out.exists() and any(out.iterdir()):
        if (out / INDEX).exists():
            raise PacoError(f"sweep folder {out} exists; continue it with paco sweep --resume {out}")
        raise PacoError(f"--out {out} exists and is not empty; choose a new folder")
    p = plan(recipe, 1.0 if scale is None else scale) if recipe else None
    base = [x for s in (p.settings if p else ()) for x in ("--set", s)] + given
    cfg, _ = _resolve(train_parser, base)
    variants = (parse_variants(variants_text) if variants_text
                else list(p.variants) if p else [variant_name(cfg.agent)])
    seeds = parse_seeds(seeds_text) if seeds_text else list(p.seeds) if p else [cfg.seed]
    trials = []
    for variant, seed in grid(variants, seeds):
        argv = [*base, "--variant", variant, "--seed", str(seed)]
        with contextlib.redirect_stderr(io.StringIO()):  # task-name notices: shown once above
            cfg, tasks = _resolve(train_parser, argv)
        trials.append(Trial(_trial_name(cfg, tasks), variant, seed, argv,
                            -(-cfg.total_steps // len(tasks)) * len(tasks)))
    meta = {
        "format": FORMAT,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "recipe": p.recipe if p else None,
        "view": p.view if p else None,
        "scale": p.scale if p else None,
        "eval_points": list(p.eval_points) if p else None,
        "grid": {"variants": variants, "seeds": seeds},
        "train_args": base,
    }
    return Sweep(out, meta, trials)


def _resolve(parser: argparse.ArgumentParser, argv: list[str]) -> tuple[TrainConfig, list[str]]:
    """The config and task list that ``paco train ARGV`` would run, or its one-line error."""
    ns = parser.parse_args(argv)
    cfg = train_config_from_args(ns)
    tasks = list(task_list(cfg.env))
    parse_fault(ns.inject_fault, tasks)
    return cfg, tasks


def _trial_name(cfg: TrainConfig, tasks: list[str]) -> str:
    """``paco-mt10-rand-s0``: variant, task set, goals, seed."""
    what = cfg.env.benchmark if not cfg.env.tasks else f"{len(tasks)}tasks"
    if len(tasks) == 1:
        what = short_name(tasks[0])
    goals = "rand" if cfg.env.goals == "random" else "fixed"
    return f"{variant_name(cfg.agent)}-{what}-{goals}-s{cfg.seed}"


class Progress:
    """A line per trial whenever its state or step changes, under one overall bar."""

    def __init__(self, trials: list[Trial], bar: bool) -> None:
        self.trials = trials
        self.width = max(len(t.name) for t in trials)
        self.shown: dict[str, tuple[Any, ...]] = {}
        self.bar = tqdm(total=sum(t.total_steps for t in trials), unit="step", unit_scale=True,
                        dynamic_ncols=True, disable=not bar, file=sys.stderr, mininterval=1.0,
                        desc="sweep")

    def update(self) -> None:
        """Print the trials that changed and move the bar to the steps done so far."""
        for t in self.trials:
            key = (t.state, t.env_steps, t.attempts)
            if self.shown.get(t.name) != key:
                self.shown[t.name] = key
                self.write(self.line(t))
        self.bar.n = sum(t.total_steps if t.state == "done" else t.env_steps for t in self.trials)
        states = [t.state for t in self.trials]
        self.bar.set_postfix_str(", ".join(f"{states.count(s)} {s}" for s in dict.fromkeys(states)))

    def line(self, t: Trial) -> str:
        """``name  state  step N/TOTAL  success S  attempt A``."""
        success = "   -" if t.success is None else f"{t.success:.2f}"
        digits = len(str(t.total_steps))
        return (f"{t.name:<{self.width}}  {t.state:<11}  step {t.env_steps:>{digits}}"
                f"/{t.total_steps}  success {success}  attempt {t.attempts}")

    def write(self, text: str) -> None:
        """A line above the bar."""
        tqdm.write(text, file=sys.stderr)

    def close(self) -> None:
        self.bar.close()


def drive(sweep: Sweep, runner: Runner, max_retries: int, progress: bool = True) -> int:
    """Run every unfinished trial, retrying each up to ``max_retries`` times.

    Returns 0 when all are done, 1 when some failed, 130 when interrupted (SIGINT or SIGTERM;
    running trials write a checkpoint first, and ``--resume`` continues them).
    """
    view = Progress(sweep.trials, progress)
    start = time.time()
    attempts = _Attempts(sweep, runner, max_retries, view)
    old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        attempts.run()
    except KeyboardInterrupt:
        attempts.stop()
        view.close()
        summary(sweep, time.time() - start)
        print(f"\ncontinue with: paco sweep --resume {sweep.root}")
        return 130
    finally:
        signal.signal(signal.SIGTERM, old_term)
        runner.close()
    view.close()
    summary(sweep, time.time() - start)
    return 0 if all(t.state == "done" for t in sweep.trials) else 1


class _Attempts:
    """The steps of `drive`: submit the trials, settle each outcome (done, retry or failed),
    follow the running ones, and stop them all when interrupted."""

    def __init__(self, sweep: Sweep, runner: Runner, max_retries: int, view: Progress) -> None:
        self.sweep, self.runner, self.max_retries, self.view = sweep, runner, max_retries, view
        self.by_name = {t.name: t for t in sweep.trials}
        self.tries = dict.fromkeys(self.by_name, 0)
        self.log_size: dict[str, int] = {}
        self.todo = [t for t in sweep.trials if t.state != "done"]
        self.active = {t.name for t in self.todo}

    def submit(self, t: Trial) -> None:
        """Queue a new attempt of the trial, noting its log's size to see when it starts."""
        self.tries[t.name] += 1
        t.attempts += 1
        t.state = "queued"
        self.log_size[t.name] = _size(self.sweep.root / f"{t.name}.log")
        self.runner.submit(self.sweep.job(t))

    def run(self) -> None:
        """Submit the unfinished trials, then poll, settle and follow until none is active."""
        for t in self.todo:
            self.submit(t)
        self.sweep.save()
        self.view.update()
        while self.active:
            for name, outcome in self.runner.poll(POLL_SECONDS):
                self.settle(name, outcome)
            for name in self.active:
                _follow(self.by_name[name], self.sweep.root, self.log_size[name])
            self.sweep.save()
            self.view.update()

    def settle(self, name: str, outcome: dict[str, Any] | BaseException) -> None:
        """Record how an attempt ended: done, a retry while retries are left, else failed."""
        t = self.by_name[name]
        _record(t, outcome)
        if t.state == "done":
            self.active.discard(name)
        elif self.tries[name] <= self.max_retries:
            self.view.write(f"{name}: {t.error}; retrying from its newest checkpoint "
                            f"(retry {self.tries[name]} of {self.max_retries})")
            self.submit(t)
        else:
            t.state = "failed"
            self.active.discard(name)

    def stop(self) -> None:
        """Stop the running trials and record where each active one was left."""
        self.view.write("interrupted: stopping the running trials (each writes a checkpoint)")
        self.runner.stop()
        for name in self.active:
            t = self.by_name[name]
            if t.state == "queued":  # this attempt never started
                t.attempts -= 1
                t.state = "pending"
            else:  # it ended without an outcome
                t.returncodes.append(None)
                t.state = "interrupted"
            t.env_steps, t.success = last_metrics(self.sweep.root / name)
        self.sweep.save()


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except FileNotFoundError:
        return 0


def _follow(t: Trial, root: Path, log_size: int) -> None:
    """Move a queued trial to running once its attempt has started; read its newest row."""
    if t.state == "queued" and _size(root / f"{t.name}.log") > log_size:
        t.state = "running"
    if t.state == "running":
        t.env_steps, t.success = last_metrics(root / t.name)


def _record(t: Trial, outcome: dict[str, Any] | BaseException) -> None:
    """Update a trial from how its attempt ended: done, or an error to retry."""
    if isinstance(outcome, BaseException):
        first = (str(outcome).strip().splitlines() or [""])[0][:300]
        t.returncodes.append(None)
        t.error = f"{type(outcome).__name__}: {first}"
        t.state = "queued"
        return
    rc = outcome["returncode"]
    t.returncodes.append(rc)
    t.env_steps, t.success = outcome["env_steps"], outcome["success"]
    if rc == 0 and t.env_steps >= t.total_steps:
        t.state, t.error, t.final_success = "done", None, t.success
        return
    if rc == 0:
        t.error = f"ended at {t.env_steps} of {t.total_steps} env steps"
    elif rc < 0 or rc > 128:
        t.error = f"stopped by {_signal_name(abs(rc) % 128)}"
    else:
        t.error = f"exited with code {rc}: {outcome['error']}"
    t.state = "queued"


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def summary(sweep: Sweep, seconds: float) -> None:
    """Print the trials' states and final success, the failures, and what to run next."""
    states = [t.state for t in sweep.trials]
    counts = ", ".join(f"{states.count(s)} {s}" for s in dict.fromkeys(states))
    print(f"sweep {sweep.root}: {len(states)} trials: {counts} ({seconds / 60:.1f} min)")
    width = max(5, *(len(t.name) for t in sweep.trials))
    print(f"{'trial':<{width}}  {'state':<11}  attempts  {'env_steps':>10}  success")
    for t in sweep.trials:
        success = "-" if t.success is None else f"{t.success:.2f}"
        print(f"{t.name:<{width}}  {t.state:<11}  {t.attempts:>8}  {t.env_steps:>10}  {success:>7}")
    for t in sweep.trials:
        if t.state == "failed":
            print(f"failed: {t.name}: {t.error} (log: {sweep.root / (t.name + '.log')})")
    view = sweep.meta.get("view") or "--tables --curves"
    points = sweep.meta.get("eval_points") or []
    if view == "--tables" and len(points) > 1:
        view += " --at-steps " + ",".join(map(str, points))
    print(f"index: {sweep.root / INDEX}\nnext: paco analyze {view} --runs {sweep.root}")
