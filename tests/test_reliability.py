"""Faults a long run meets: kills, signals, corrupted or crafted files, exploding losses."""

import csv
import os
import pickle
import random
import signal
import subprocess
import sys
import time
from dataclasses import replace

import pytest
import torch

import paco
from paco.checkpoint import MAGIC, read_checkpoint, run_checkpoints, save_checkpoint
from paco.cli import main
from paco.config import preset
from paco.errors import PacoError
from paco.train import FaultInjection, train

STEPS = 800


def metrics(run_dir):
    with open(run_dir / "metrics.csv", newline="") as f:
        text = f.read()
    assert text.endswith("\n")  # no partial line
    return list(csv.DictReader(text.splitlines()))


TIMINGS = ("steps_per_s", "interval_steps_per_s", "seconds_", "peak_rss_mib")
"""metrics.csv columns that measure the machine, not the learning."""


def comparable(rows):
    return [{k: v for k, v in r.items() if not k.startswith(TIMINGS)} for r in rows]


def train_cmd(run_dir, *extra):
    return [sys.executable, "-m", "paco.cli", "train", "--preset", "smoke", "--steps", str(STEPS),
            "--save-buffer", "--no-progress", "--run-dir", str(run_dir), *extra]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run = tmp_path_factory.mktemp("ref") / "run"
    done = subprocess.run(train_cmd(run), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return run


def wait_for_checkpoints(run, n, proc, timeout=300):
    deadline = time.time() + timeout
    while time.time() < deadline and len(run_checkpoints(run)) < n and proc.poll() is None:
        time.sleep(0.05)


def test_sigkill_at_a_random_moment_then_resume_matches_uninterrupted(tmp_path, uninterrupted):
    run = tmp_path / "run"
    proc = subprocess.Popen(train_cmd(run), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_for_checkpoints(run, 1, proc)
    time.sleep(random.uniform(0.0, 1.5))
    proc.kill()
    proc.wait()
    assert proc.returncode in (-signal.SIGKILL, 0)
    leftovers = [p for p in run.rglob("*") if p.name.endswith(".tmp")]
    resumed = subprocess.run([sys.executable, "-m", "paco.cli", "train", "--resume", str(run),
                              "--no-progress"], capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    # Same steps, same layout, and -- with the replay buffer saved and checkpoints on episode
    # boundaries -- the very same numbers.
    assert comparable(metrics(run)) == comparable(metrics(uninterrupted))
    assert [p.name for p in run_checkpoints(run)] == [p.name for p in run_checkpoints(uninterrupted)]
    a, b = read_checkpoint(run_checkpoints(run)[-1]), read_checkpoint(run_checkpoints(uninterrupted)[-1])
    for key in a["agent"]:
        assert torch.equal(a["agent"][key], b["agent"][key]), key
    assert not any(p.exists() for p in leftovers)  # temp files of a killed write are cleared
    assert not list(run.rglob("*.tmp"))


def test_sigterm_writes_a_checkpoint_and_exits_143(tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen(train_cmd(run, "--steps", "100000"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    wait_for_checkpoints(run, 1, proc)
    first = len(run_checkpoints(run))
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "SIGTERM" in err and "--resume" in err
    steps = read_checkpoint(run_checkpoints(run)[-1])["env_steps"]
    assert len(run_checkpoints(run)) >= first and steps < 100000


def test_resume_skips_a_corrupted_newest_checkpoint(tmp_path, capsys):
    run = tmp_path / "run"
    cfg = replace(preset("smoke"), total_steps=400)
    train(cfg, run, progress=False)
    newest = run_checkpoints(run)[-1]
    newest.write_bytes(newest.read_bytes()[: len(MAGIC) + 200])  # truncated
    with pytest.raises(PacoError, match="corrupted or truncated"):
        paco.load(newest)
    result = train(replace(cfg, total_steps=600), run, resume=True, progress=False)
    err = capsys.readouterr().err
    assert "trying an older checkpoint" in err and newest.name in err
    assert result.env_steps == 600
    assert [int(r["env_steps"]) for r in metrics(run)] == [200, 400, 600]
    # the broken file is kept aside, and does not count among the newest checkpoints kept
    assert (run / "checkpoints" / f"{newest.name}.corrupt").exists()
    assert [read_checkpoint(p)["env_steps"] for p in run_checkpoints(run)] == [200, 400, 600]


class _RunsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_crafted_pickle_cannot_run_code(tmp_path, capsys):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.ckpt"
    import hashlib
    import io

    buf = io.BytesIO()
    torch.save({"tasks": ["reach-v3"], "payload": _RunsCode(marker)}, buf)
    body = buf.getvalue()
    evil.write_bytes(MAGIC + hashlib.sha256(body).hexdigest().encode() + b"\n" + body)
    assert b"system" in body  # the file really carries the call
    with pytest.raises(PacoError, match="not plain data"):
        read_checkpoint(evil)
    assert main(["eval", "--checkpoint", str(evil)]) == 2
    assert not marker.exists()
    raw = tmp_path / "raw.pt"  # a plain torch.save pickle, no header at all
    raw.write_bytes(pickle.dumps(_RunsCode(marker)))
    assert main(["eval", "--checkpoint", str(raw)]) == 2
    assert not marker.exists()
    assert "not a paco checkpoint" in capsys.readouterr().err


def test_nan_is_never_written_into_a_checkpoint(tmp_path):
    with pytest.raises(PacoError, match="NaN or Inf"):
        save_checkpoint(tmp_path / "x.ckpt", {"agent": {"w": torch.tensor([1.0, float("nan")])}})
    assert not (tmp_path / "x.ckpt").exists()


def test_injected_explosion_is_masked_and_reset_under_paco(tmp_path):
    cfg = replace(preset("smoke"), total_steps=600)
    run = tmp_path / "paco"
    fault = FaultInjection("push-v3", at_step=300, scale=1e30)
    result = train(cfg, run, progress=False, fault=fault)
    rows = metrics(run)
    assert [int(r["extreme_push-v3"]) for r in rows] == [0, 51, 100]  # env steps 300..400 are 51 updates
    assert all(int(r["extreme_reach-v3"]) == 0 for r in rows)
    log = (run / "events.log").read_text()
    assert "push-v3" in log and "reach-v3" not in log and "w reset" in log
    assert all(torch.isfinite(p).all() for p in result.agent.parameters())
    # the healthy task trains on as before the fault; the faulty one shows its exploded loss
    assert all(float(r["critic_loss_reach-v3"]) < 1e3 for r in rows)
    assert float(rows[0]["critic_loss_push-v3"]) < 1e3
    assert all(float(r["critic_loss_push-v3"]) > 1e25 for r in rows[1:])


def test_a_task_masked_on_every_update_is_reported(tmp_path, monkeypatch, capfd):
    monkeypatch.setattr("paco.train.MASKED_STREAK_WARNING", 100)  # 1000 in a real run
    cfg = replace(preset("smoke"), total_steps=600)
    cfg = replace(cfg, agent=replace(cfg.agent, extreme_loss="mask"))  # masked, never reset
    run = tmp_path / "maskout"
    train(cfg, run, progress=False, fault=FaultInjection("push-v3", at_step=300, scale=1e30))
    rows = metrics(run)
    # the longest run of consecutive masked updates in each interval: it goes on across them
    assert [int(r["masked_streak_push-v3"]) for r in rows] == [0, 51, 151]
    assert all(int(r["masked_streak_reach-v3"]) == 0 for r in rows)
    warnings = [ln for ln in (run / "events.log").read_text().splitlines() if "warning" in ln]
    assert warnings == ["env step 600: warning: push-v3 was masked on 151 consecutive updates: "
                        "it is not learning"]
    assert warnings[0] in capfd.readouterr().err


def test_injected_explosion_stops_vanilla_with_a_clear_message(tmp_path):
    cfg = replace(preset("smoke"), total_steps=600)
    cfg = replace(cfg, agent=replace(cfg.agent, extreme_loss="off"))
    run = tmp_path / "vanilla"
    with pytest.raises(PacoError, match="diverged.*last good checkpoint"):
        train(cfg, run, progress=False, fault=FaultInjection("push-v3", 300, 1e30))
    kept = run_checkpoints(run)
    assert [read_checkpoint(p)["env_steps"] for p in kept] == [200]  # the last good one


@pytest.mark.parametrize(("at_step", "message"), [
    (250, "the actor's actions are NaN"),  # found while exploring
    (400, "agent.composition is NaN"),  # the update right before an evaluation
])
def test_nan_never_reaches_the_simulator(tmp_path, capfd, at_step, message):
    cfg = replace(preset("smoke"), total_steps=600)
    cfg = replace(cfg, agent=replace(cfg.agent, extreme_loss="off"))
    with pytest.raises(PacoError, match=rf"diverged at \d+ env steps: .*{message}.*"
                                        r"last good checkpoint is .*step_000000000200"):
        train(cfg, tmp_path / "run", progress=False,
              fault=FaultInjection("reach-v3", at_step, 1e38))
    assert "unstable" not in capfd.readouterr().err  # MuJoCo's warning about NaN controls


def test_second_ctrl_c_exits_at_once(capsys):
    """The first SIGINT asks for a checkpoint; a second one, before the stop, exits at once.

    Driven through the real handler: two SIGINTs sent to a child within microseconds
    coalesce into one in the kernel, so a subprocess test could not tell them apart.
    """
    from paco.train import _StopFlag

    with _StopFlag() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.signum == signal.SIGINT
        with pytest.raises(SystemExit) as exc:
            os.kill(os.getpid(), signal.SIGINT)
    assert exc.value.code == 130
    assert "interrupted again" in capsys.readouterr().err
