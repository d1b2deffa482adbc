"""Run trials: one ``paco train`` subprocess each, serially in threads or as Ray tasks.

`run_trial` is the unit of work on both paths. It starts a fresh run, or resumes the trial's
run folder when it already holds a run, so a retry continues from the newest checkpoint.
"""

from __future__ import annotations

import csv
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any

from paco.errors import PacoError

# The names paco.run_folder uses; not imported from there because it loads torch, and Ray
# workers only wait on a subprocess.
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
TRIAL_MODULE = "paco.sweep.trial"
PARENT_ENV = "PACO_SWEEP_PARENT_PID"
RAY_MISSING = (
    "Ray is not installed; install the extra with pip install -e '.[ray]' in the paco "
    "checkout (or pip install 'ray[default]>=2.9'), "
    "or run the trials one by one with --local-serial"
)


def last_metrics(run_dir: Path) -> tuple[int, float | None]:
    """(env steps, mean success) of a run's newest evaluation; (0, None) before the first."""
    try:
        with open(Path(run_dir) / METRICS_FILE, newline="") as f:
            rows = list(csv.DictReader(f))
    except (FileNotFoundError, csv.Error):
        return 0, None
    if not rows:
        return 0, None
    return int(rows[-1]["env_steps"]), float(rows[-1]["mean_success"])


def run_trial(args: list[str], run_dir: str, log: str, threads: int,
              stop: threading.Event | None = None) -> dict[str, Any]:
    """Run one attempt of a trial to its end and say how it ended.

    ``stop`` (serial runs) or a Ray cancellation (a KeyboardInterrupt here) sends the
    training process one SIGTERM, so it writes a checkpoint before it exits.
    """
    path = Path(run_dir)
    # A run folder with a config.json is resumed: the run takes its config from there, and
    # the args still carry what lives outside it (--inject-fault). Without one (a first
    # attempt, or one that died before writing it) the folder is started afresh.
    resume = (path / CONFIG_FILE).exists()
    where = ["--resume", run_dir] if resume else ["--run-dir", run_dir, "--overwrite"]
    cmd = [sys.executable, "-m", TRIAL_MODULE, *args, *where, "--no-progress"]
    env = {**os.environ, PARENT_ENV: str(os.getpid())}
    env.setdefault("OMP_NUM_THREADS", str(threads))
    with open(log, "a") as out:
        out.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} pid {os.getpid()}: "
                  f"{shlex.join(cmd)}\n")
        out.flush()
        # A session of its own: a Ctrl-C at the terminal reaches the sweep, which stops each
        # trial with exactly one signal (a second one would skip the checkpoint).
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            while (rc := _wait(proc, 0.5)) is None:
                if stop is not None and stop.is_set():
                    proc.send_signal(signal.SIGTERM)
                    proc.wait()  # one signal only: let it write its checkpoint
        except KeyboardInterrupt:
            proc.send_signal(signal.SIGTERM)
            proc.wait()
            raise
    env_steps, success = last_metrics(path)
    return {"returncode": rc, "env_steps": env_steps, "success": success,
            "error": None if rc == 0 else _last_line(Path(log))}


def _wait(proc: subprocess.Popen, timeout: float) -> int | None:
    """The exit code, or None if still running after ``timeout`` seconds."""
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        return None


def _last_line(log: Path) -> str | None:
    """The log's last non-blank line (a failed run's error), cut to 300 characters."""
    try:
        lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return None
    return lines[-1][:300] if lines else None


Job = tuple[str, list[str], str, str]
"""(trial name, train args, run folder, log file)."""


class SerialRunner:
    """One trial at a time, in this process (``--local-serial``, no Ray)."""

    def __init__(self, threads: int) -> None:
        self.threads = threads
        self.stop_event = threading.Event()
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="paco-trial")
        self.futures: dict[Future, str] = {}

    def submit(self, job: Job) -> None:
        name, args, run_dir, log = job
        future = self.pool.submit(run_trial, args, run_dir, log, self.threads, self.stop_event)
        self.futures[future] = name

    def poll(self, timeout: float) -> list[tuple[str, dict[str, Any] | BaseException]]:
        """The trials that ended within ``timeout`` seconds, with their outcome or error."""
        done, _ = wait(list(self.futures), timeout=timeout, return_when=FIRST_COMPLETED)
        out: list[tuple[str, dict[str, Any] | BaseException]] = []
        for future in done:
            name = self.futures.pop(future)
            error = future.exception()
            out.append((name, error if error is not None else future.result()))
        return out

    def stop(self) -> None:
        """Drop queued trials; the running one checkpoints and exits."""
        for future in self.futures:
            future.cancel()
        self.stop_event.set()
        self.pool.shutdown(wait=True)

    def close(self) -> None:
        self.pool.shutdown(wait=True)


class RayRunner:
    """Each trial a Ray task holding ``cpus`` CPUs and ``gpus`` GPUs, on a local Ray or a cluster.

    The sweep folder must be reachable at the same path from every node (a shared filesystem)
    for the driver to follow progress; results come back with each task either way.
    """

    def __init__(self, address: str | None, cpus: float, gpus: float) -> None:
        try:
            import ray
        except ImportError:
            raise PacoError(RAY_MISSING) from None
        self.ray = ray
        self.cpus, self.gpus = cpus, gpus
        self.local = address is None
        try:
            if self.local:
                ray.init(address="local", num_cpus=os.cpu_count(), include_dashboard=False,
                         log_to_driver=False, logging_level="ERROR",
                         object_store_memory=200 * 1024**2)
            else:
                ray.init(address=address, log_to_driver=False, logging_level="ERROR")
        except (ConnectionError, RuntimeError, ValueError) as e:
            first = (str(e).strip().splitlines() or [type(e).__name__])[0]
            raise PacoError(f"cannot start or join Ray at {address or 'local'}: {first}") from None
        self._check_resources()
        self.task = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=0)(run_trial)
        self.refs: dict[Any, str] = {}

    def _check_resources(self) -> None:
        have = self.ray.cluster_resources()
        for key, need, flag in (("CPU", self.cpus, "--cpus-per-trial"),
                                ("GPU", self.gpus, "--gpus-per-trial")):
            if need <= have.get(key, 0):
                continue
            message = f"{flag} {need:g} asks for more than Ray has ({have.get(key, 0):g} {key})"
            if self.local:
                self.ray.shutdown()
                raise PacoError(message)
            print(f"warning: {message}; trials wait until the cluster grows", file=sys.stderr)

    def submit(self, job: Job) -> None:
        name, args, run_dir, log = job
        threads = max(1, int(self.cpus))
        self.refs[self.task.options(name=f"paco-{name}").remote(args, run_dir, log, threads)] = name

    def poll(self, timeout: float) -> list[tuple[str, dict[str, Any] | BaseException]]:
        """The trials that ended within ``timeout`` seconds, with their outcome or error."""
        if not self.refs:
            time.sleep(timeout)
            return []
        ready, _ = self.ray.wait(list(self.refs), num_returns=len(self.refs), timeout=timeout)
        out: list[tuple[str, dict[str, Any] | BaseException]] = []
        for ref in ready:
            name = self.refs.pop(ref)
            try:
                out.append((name, self.ray.get(ref)))
            except Exception as e:  # a crashed worker or lost node: the trial is retried
                out.append((name, e))
        return out

    def stop(self) -> None:
        """Cancel every trial; running ones checkpoint and exit, then Ray shuts down."""
        refs = list(self.refs)
        for ref in refs:
            self.ray.cancel(ref)
        if refs:
            self.ray.wait(refs, num_returns=len(refs), timeout=120)
        self.close()

    def close(self) -> None:
        self.ray.shutdown()
