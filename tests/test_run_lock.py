"""One writer per run folder: a process that would write a run folder while another writes it
is refused (exit 2, one line naming the holder's pid) and changes nothing; readers go on; the
lock of a holder killed by SIGKILL goes with it."""

import fcntl
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from paco.bases import park, ship
from paco.checkpoint import read_checkpoint, run_checkpoints
from paco.config import preset
from paco.errors import PacoError
from paco.run_folder import LOCK_FILE, fork_run, prepare_run_dir, writing
from paco.train import train


def paco(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "paco.cli", *args], capture_output=True,
                          text=True, timeout=300, env=os.environ | {"OMP_NUM_THREADS": "1"})


def files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def holder_pid(folder: Path) -> int | None:
    try:
        return int((folder / LOCK_FILE).read_text())
    except (FileNotFoundError, ValueError):
        return None


def locked_by_another(folder: Path) -> bool:
    """Whether a second open file of the lock file is refused the lock, as a second process
    would be (flock locks belong to open files)."""
    fd = os.open(folder / LOCK_FILE, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


def newest_steps(run: Path) -> int:
    return read_checkpoint(run_checkpoints(run)[-1])["env_steps"]


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("base") / "run"
    train(replace(preset("smoke"), total_steps=200), run, progress=False)
    return run


@pytest.fixture
def held(base, tmp_path):
    """A run being resumed by another process, stopped (SIGSTOP) once it holds the lock, so
    that its files stay as they are; killed after the test."""
    run = fork_run(base, tmp_path / "run")
    proc = subprocess.Popen([sys.executable, "-m", "paco.cli", "train", "--resume", str(run),
                             "--steps", "100000", "--no-progress"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=os.environ | {"OMP_NUM_THREADS": "1"})
    deadline = time.time() + 120
    while holder_pid(run) != proc.pid and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    assert holder_pid(run) == proc.pid, f"the first writer ended ({proc.poll()}) or never locked"
    proc.send_signal(signal.SIGSTOP)
    yield run, proc
    proc.kill()
    proc.wait()


def test_a_second_writer_is_refused_readers_are_not_and_a_killed_holder_lets_go(held, base,
                                                                                tmp_path):
    run, holder = held
    before = files(run)
    writers = [["train", "--resume", str(run), "--steps", "1200"],
               ["train", "--preset", "smoke", "--run-dir", str(run), "--overwrite"],
               ["train", "--resume", str(base), "--run-dir", str(run), "--overwrite"],
               ["extend", "--resume", str(run)]]
    for argv in writers:
        done = paco(*argv, "--no-progress")
        assert done.returncode == 2, (argv, done.stderr)
        assert done.stderr.splitlines() == [
            f"paco {argv[0]}: error: {run} is being written by another paco process "
            f"(pid {holder.pid}); wait for it or stop it"], argv
    assert files(run) == before

    assert paco("eval", "--checkpoint", str(run), "--episodes", "1").returncode == 0
    fork = fork_run(run, tmp_path / "fork")  # what --resume RUN --run-dir FORK starts with
    newest = run_checkpoints(run)[-1].relative_to(run)
    assert files(fork)[str(newest)] == before[str(newest)]
    assert files(run) == before

    holder.kill()
    holder.wait()
    assert holder_pid(run) == holder.pid  # a killed holder leaves its file, unlocked
    steps = newest_steps(run) + 200
    resumed = paco("train", "--resume", str(run), "--steps", str(steps), "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert newest_steps(run) == steps
    assert not (run / LOCK_FILE).exists()  # a clean end removes it


def test_the_lock_file_names_its_holder_and_goes_with_a_clean_end(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / LOCK_FILE).write_text("999999999999\n")  # a killed holder's
    with writing(run):
        assert (run / LOCK_FILE).read_text() == f"{os.getpid()}\n"
        assert locked_by_another(run)
        with writing(run):  # this process holds it: taken again, still held after
            pass
        assert locked_by_another(run)
    assert list(run.iterdir()) == []
    with writing(tmp_path / "made" / "here"):  # made for the lock, then nothing written
        assert (tmp_path / "made" / "here" / LOCK_FILE).exists()
    assert list((tmp_path / "made").iterdir()) == []


def test_a_new_run_overwrites_all_but_the_lock_it_holds(tmp_path):
    run = tmp_path / "run"
    with writing(run):
        prepare_run_dir(run, resume=False, overwrite=False)  # the lock file alone is no run
        (run / "metrics.csv").write_text("old\n")
        with pytest.raises(PacoError, match="already exists"):
            prepare_run_dir(run, resume=False, overwrite=False)
        lock = (run / LOCK_FILE).stat().st_ino
        prepare_run_dir(run, resume=False, overwrite=True)
        assert sorted(p.name for p in run.iterdir()) == [LOCK_FILE, "checkpoints"]
        assert (run / LOCK_FILE).stat().st_ino == lock and locked_by_another(run)


def test_park_and_ship_copy_no_lock(base, tmp_path, monkeypatch):
    monkeypatch.setattr("paco.bases.IN_PROGRESS_ROOT", tmp_path / "in-progress")
    monkeypatch.setattr("paco.bases.SHIPPED_ROOT", tmp_path / "shipped")
    with writing(base):  # parked and shipped while a process writes it
        parked = park(base)
        shipped = ship(base, "tiny", "paco train --preset smoke --steps 200", "a test base",
                       episodes=2)
    for copy in (parked, shipped):
        assert [f.name for f in run_checkpoints(copy)] == [run_checkpoints(base)[-1].name]
        assert not [name for name in files(copy) if LOCK_FILE in name]


def test_without_fcntl_nothing_is_locked(tmp_path, monkeypatch):
    monkeypatch.setattr("paco.run_folder.fcntl", None)
    with writing(tmp_path / "run"):
        prepare_run_dir(tmp_path / "run", resume=False, overwrite=False)
        assert not (tmp_path / "run" / LOCK_FILE).exists()
