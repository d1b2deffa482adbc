"""The trained bases shipped in checkpoints/, what the commands do without --checkpoint, and
training that outlives its machine: resuming from a checkpoint without its replay buffer."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import paco
from paco.bases import (
    SHIP_EPISODES,
    SHIPPED_ROOT,
    base_holding,
    default_checkpoint,
    park,
    read_manifest,
    sha256,
    ship,
    shipped_bases,
    verify,
)
from paco.bases import main as bases_main
from paco.buffer import TaskReplayBuffer
from paco.checkpoint import read_checkpoint, run_checkpoints
from paco.cli import main
from paco.config import preset
from paco.train import _Projection, train

SHIPPED = ("transfer", "quick")


@pytest.mark.parametrize("name", SHIPPED)
def test_each_shipped_base_matches_its_manifest_loads_and_acts(name):
    manifest = verify(name)  # exactly one checkpoint, the one named, with its SHA-256
    folder = SHIPPED_ROOT / name
    file = folder / manifest["file"]
    assert sha256(file) == manifest["sha256"] and file.stat().st_size == manifest["bytes"]
    ckpt = read_checkpoint(file)  # the safe loader: magic, hash, weights_only
    assert "buffer" not in ckpt and ckpt["env_steps"] == manifest["env_steps"]
    assert ckpt["tasks"] == manifest["tasks"]
    ev = manifest["evaluation"]
    assert ev["episodes"] >= SHIP_EPISODES and set(ev["success"]) == set(manifest["tasks"])
    assert manifest["solves"] == [t for t in manifest["tasks"] if ev["success"][t] >= 0.8]
    for key in ("command", "commit", "seed", "goals", "episode_length", "resumes"):
        assert key in manifest
    policy = paco.load(name)  # by its short name
    assert policy.path == file
    obs = np.random.default_rng(0).normal(size=(5, 39)).astype(np.float32)
    for task in policy.tasks:
        actions = policy.act(obs, task)
        assert actions.shape == (5, 4) and np.isfinite(actions).all()
        assert np.abs(actions).max() <= 1.0


def test_the_shipped_bases_are_small():
    sizes = [read_manifest(SHIPPED_ROOT / n)["bytes"] for n in shipped_bases()]
    assert set(SHIPPED) <= set(shipped_bases())
    assert max(sizes) < 8 * 2**20 and sum(sizes) < 20 * 2**20


def test_commands_use_the_users_newest_run_else_the_shipped_base(tmp_path, monkeypatch, capsys,
                                                                smoke_run):
    monkeypatch.chdir(tmp_path)  # a fresh clone's checkpoints/ holds no run of the user's
    assert default_checkpoint() == SHIPPED_ROOT / "transfer"
    assert "using the shipped base 'transfer'" in capsys.readouterr().err
    (tmp_path / "checkpoints").mkdir()
    run = Path("checkpoints") / "mine"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "step_000000000400.ckpt").write_bytes(
        run_checkpoints(smoke_run.run_dir)[-1].read_bytes())
    assert default_checkpoint() == run
    assert "using your newest run" in capsys.readouterr().err


def smoke(total_steps: int, save_buffer: bool = False):
    return replace(preset("smoke"), total_steps=total_steps, save_buffer=save_buffer)


@pytest.fixture
def sample_sizes(monkeypatch):
    """The buffer's size at every sample (the real sample still runs)."""
    sizes: list[int] = []
    original = TaskReplayBuffer.sample

    def recording(self, per_task, generator=None):
        sizes.append(self.size)
        return original(self, per_task, generator)

    monkeypatch.setattr(TaskReplayBuffer, "sample", recording)
    return sizes


def test_a_resume_without_the_buffer_refills_it_before_updating(tmp_path, sample_sizes, capsys):
    cfg = smoke(400)
    run = tmp_path / "run"
    train(smoke(200), run, progress=False)
    assert "buffer" not in read_checkpoint(run_checkpoints(run)[-1])
    sample_sizes.clear()
    capsys.readouterr()
    result = train(cfg, run, resume=True, progress=False)
    assert "refilling it with 50 env steps per task" in capsys.readouterr().err
    explore = cfg.exploration_steps
    assert sample_sizes[0] >= explore  # per task: the buffer holds one row per task and step
    vsteps_after = (400 - 200) // len(result.tasks)
    assert len(sample_sizes) == vsteps_after - explore + 1
    ckpt = read_checkpoint(run_checkpoints(run)[-1])
    assert ckpt["updates"] == read_checkpoint(run / "checkpoints" / "step_000000000200.ckpt")[
        "updates"] + len(sample_sizes)


def test_a_resume_with_the_buffer_updates_at_once(tmp_path, sample_sizes):
    run = tmp_path / "run"
    train(smoke(200, save_buffer=True), run, progress=False)
    sample_sizes.clear()
    train(smoke(400, save_buffer=True), run, resume=True, progress=False)
    assert sample_sizes[0] == 200 // 2 + 1


def test_a_shipped_base_is_continued_in_a_folder_of_ones_own(tmp_path, monkeypatch, capsys,
                                                           smoke_run):
    monkeypatch.setattr("paco.bases.SHIPPED_ROOT", tmp_path / "shipped")
    base = ship(smoke_run.run_dir, "tiny", "paco train --preset smoke", "a test base", episodes=2)
    manifest = read_manifest(base)
    assert manifest["evaluation"]["episodes"] == 2 and manifest["resumes"] == 0
    before = {p: p.read_bytes() for p in base.rglob("*") if p.is_file()}
    capsys.readouterr()
    code = main(["train", "--resume", "tiny", "--steps", "600", "--no-progress"])
    assert code == 2 and "does not change" in capsys.readouterr().err
    mine = tmp_path / "mine"
    assert main(["train", "--resume", "tiny", "--run-dir", str(mine), "--steps", "600",
                 "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "is left as it is" in err and "refilling" in err
    assert {p: p.read_bytes() for p in base.rglob("*") if p.is_file()} == before
    record = json.loads((mine / "config.json").read_text())
    assert record["forked_from"][0]["env_steps"] == 400 and len(record["resumed"]) == 1
    assert read_checkpoint(run_checkpoints(mine)[-1])["env_steps"] == 600
    code = main(["train", "--resume", "tiny", "--run-dir", str(mine), "--no-progress"])
    assert code == 2 and "already exists" in capsys.readouterr().err  # never over a run
    # the fork can be shipped in turn, and its manifest counts the resumes it took
    again = ship(mine, "tiny", "paco train --resume tiny --run-dir mine", "more", episodes=2)
    assert read_manifest(again)["resumes"] == 1 and len(run_checkpoints(again)) == 1


def test_a_run_continued_in_a_new_folder_may_change_its_reward(tmp_path, sample_sizes, capsys):
    """``--resume RUN --run-dir NEW --set env.drawer_open_weights=...``: the copy records the
    new reward and leaves the buffer (paid under the old one) behind, refilling it before it
    updates; RUN is untouched; in RUN's own folder, or for any other setting, it is refused."""
    run, fork = tmp_path / "run", tmp_path / "fork"
    train(smoke(200, save_buffer=True), run, progress=False)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    weights = ["--set", "env.drawer_open_weights=0.4,1.6", "--steps", "400", "--no-progress"]
    capsys.readouterr()
    assert main(["train", "--resume", str(run), *weights]) == 2
    err = capsys.readouterr().err.strip()
    assert "env.drawer_open_weights" in err and "--run-dir NEW" in err and "\n" not in err
    assert main(["train", "--resume", str(run), "--run-dir", str(fork), "--seed", "3",
                 *weights]) == 2
    assert "seed (the run has 0)" in capsys.readouterr().err and not fork.exists()

    sample_sizes.clear()
    assert main(["train", "--resume", str(run), "--run-dir", str(fork), *weights]) == 0
    err = capsys.readouterr().err
    assert "(1.0, 1.0) -> (0.4, 1.6)" in err and "refilling it with 50 env steps" in err
    assert sample_sizes[0] <= 51 < 200 // 2  # the source's 100 rows per task did not come along
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    record = json.loads((fork / "config.json").read_text())
    assert record["config"]["env"]["drawer_open_weights"] == [0.4, 1.6]
    assert record["metaworld"]["drawer_open_weights"] == [0.4, 1.6]
    assert record["forked_from"][-1]["changed"] == {
        "env.drawer_open_weights": {"from": [1.0, 1.0], "to": [0.4, 1.6]}}
    start = read_checkpoint(fork / "checkpoints" / "step_000000000200.ckpt")
    assert "buffer" not in start
    assert list(start["config"]["env"]["drawer_open_weights"]) == [0.4, 1.6]
    source = read_checkpoint(run / "checkpoints" / "step_000000000200.ckpt")
    for name, tensor in source["agent"].items():
        assert torch.equal(tensor, start["agent"][name]), name  # the policy carries over
    assert read_checkpoint(run_checkpoints(fork)[-1])["env_steps"] == 400


def test_a_long_run_is_told_its_projected_time(monkeypatch, capsys):
    monkeypatch.setattr(_Projection, "UPDATES", 3)
    monkeypatch.setattr(_Projection, "LONG", 0.0)
    projection = _Projection(total_steps=10_000)
    for step in range(0, 8, 2):  # the 4th update ends the timing, at 6 env steps
        projection.update_done(step)
    err = capsys.readouterr().err
    assert "env steps/s here once updating" in err and "the 9,994 env steps left take" in err


def test_a_cpu_run_of_the_paper_size_says_what_fits_a_cpu():
    from paco.commands.train import cost_note

    note = cost_note("paper", replace(preset("paper"), device="cpu"), 10)
    assert "preset paper (10 tasks, K = 5" in note and "20,000,000 env steps" in note
    assert "--preset quick" in note and "paco extend --new-task drawer-close-v2" in note
    assert cost_note("quick", replace(preset("quick"), device="cpu"), 3) is None


def test_a_fresh_clone_analyzes_and_evaluates_the_shipped_base(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # no run of the user's
    capsys.readouterr()
    assert main(["analyze", "--pca", "--out", str(tmp_path / "figs")]) == 0
    out, err = capsys.readouterr()
    assert "using the shipped base 'transfer'" in err
    shipped = read_manifest(SHIPPED_ROOT / "transfer")["file"]  # checkpoints/step_N.ckpt
    assert str(tmp_path / "figs" / f"pca_{Path(shipped).stem}.png") in out.splitlines()
    assert main(["eval", "--episodes", "1", "--json"]) == 0
    out, err = capsys.readouterr()
    report = json.loads(out)
    assert "using the shipped base 'transfer'" in err
    assert report["checkpoint"] == str(SHIPPED_ROOT / "transfer" / shipped)
    assert set(report["success"]) == {"reach-v3", "door-open-v3", "drawer-open-v3"}


def test_a_fixed_goal_base_is_shipped_only_on_distinct_episodes(tmp_path, monkeypatch, capsys):
    """Fixed goals and no start offset make every evaluation episode the same one: ship says
    so in one line and leaves nothing behind; with --init-noise the manifest counts them."""
    monkeypatch.setattr("paco.bases.SHIPPED_ROOT", tmp_path / "shipped")
    run = tmp_path / "fixed"
    cfg = smoke(200)
    train(replace(cfg, env=replace(cfg.env, goals="fixed")), run, progress=False)
    args = ["ship", str(run), "--name", "tiny", "--command", "c", "--description", "d",
            "--episodes", "3"]
    assert bases_main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "one episode 3 times" in err and "--init-noise 0.01" in err and "\n" not in err
    assert not (tmp_path / "shipped").exists() or not any((tmp_path / "shipped").iterdir())
    assert bases_main([*args, "--init-noise", "0.01"]) == 0
    evaluation = read_manifest(tmp_path / "shipped" / "tiny")["evaluation"]
    assert evaluation["distinct_episodes"] == 3 and evaluation["init_noise"] == 0.01


def test_an_unfinished_run_is_parked_without_its_buffer_and_continues(tmp_path, monkeypatch,
                                                                     capsys):
    """``python -m paco.bases park RUN``: one checkpoint without the buffer, the same policy,
    the metrics up to it; parking again replaces the copy; the copy continues elsewhere."""
    monkeypatch.setattr("paco.bases.IN_PROGRESS_ROOT", tmp_path / "in-progress")
    run = tmp_path / "long-run"
    train(smoke(200, save_buffer=True), run, progress=False)
    assert bases_main(["park", str(run)]) == 0
    assert "parked" in capsys.readouterr().out
    parked = tmp_path / "in-progress" / "long-run"
    [file] = run_checkpoints(parked)
    assert "buffer" in read_checkpoint(run_checkpoints(run)[-1])
    assert "buffer" not in read_checkpoint(file) and file.name == "step_000000000200.ckpt"
    assert (parked / "metrics.csv").read_text() == (run / "metrics.csv").read_text()
    obs = np.random.default_rng(0).uniform(-1, 1, (5, 39)).astype(np.float32)
    ours, theirs = paco.load(run), paco.load(parked)
    for task in ours.tasks:
        np.testing.assert_array_equal(ours.act(obs, task), theirs.act(obs, task))

    train(smoke(400, save_buffer=True), run, resume=True, progress=False)
    park(run)
    assert [f.name for f in run_checkpoints(parked)] == ["step_000000000400.ckpt"]
    assert not list((tmp_path / "in-progress").glob(".*"))  # no staging or old copy left
    assert bases_main(["park", str(parked)]) == 2
    assert "already the parked copy" in capsys.readouterr().err
    mine = tmp_path / "mine"
    assert main(["train", "--resume", str(parked), "--run-dir", str(mine), "--steps", "500",
                 "--no-progress"]) == 0
    assert "refilling" in capsys.readouterr().err
    assert read_checkpoint(run_checkpoints(mine)[-1])["env_steps"] == 500


@pytest.fixture
def bases_copy(tmp_path, monkeypatch):
    """The shipped bases as paco ships them, copied where a check that fails cannot harm the
    repository's; the working folder holds no run of the user's."""
    root = tmp_path / "shipped"
    for name in SHIPPED:
        shutil.copytree(SHIPPED_ROOT / name, root / name)
    monkeypatch.setattr("paco.bases.SHIPPED_ROOT", root)
    monkeypatch.setattr("paco.bases.IN_PROGRESS_ROOT", root / "in-progress")
    monkeypatch.chdir(tmp_path)
    return root


def contents(folder: Path) -> dict[Path, bytes | None]:
    """Every path under ``folder`` with a file's bytes (None for a folder)."""
    return {p: p.read_bytes() if p.is_file() else None for p in folder.rglob("*")}


def test_no_user_run_writes_into_a_shipped_base(bases_copy, capsys, smoke_run):
    """Training into a base (also with --overwrite, or a fork onto it), resuming one in place,
    extending into one and parking one: each a one-line error, the bases as they were."""
    quick, transfer = bases_copy / "quick", bases_copy / "transfer"
    assert base_holding(quick / "checkpoints") == quick.resolve()
    assert base_holding(bases_copy / "quick-more") is None  # a run of one's own beside them
    before = contents(bases_copy)
    attempts = [
        (["train", "--preset", "smoke", "--run-dir", str(quick), "--overwrite"], "inside"),
        (["train", "--preset", "smoke", "--run-dir", str(quick / "sub")], "inside"),
        (["train", "--resume", str(smoke_run.run_dir), "--run-dir", str(transfer), "--overwrite"],
         "inside"),
        (["train", "--resume", "quick"], "which paco train does not change"),
        (["extend", "--checkpoint", "transfer", "--new-task", "drawer-close-v3", "--out",
          str(transfer / "mine")], "a base shipped with paco"),
        (["extend", "--checkpoint", "quick", "--new-task", "drawer-close-v3", "--out",
          str(transfer / "mine")], "a base shipped with paco"),
    ]
    for args, says in attempts:
        assert main(args) == 2, args
        err = capsys.readouterr().err.strip()
        assert says in err and "\n" not in err, (args, err)
    assert bases_main(["park", str(quick)]) == 2
    err = capsys.readouterr().err.strip()
    assert "is a base shipped with paco, not an unfinished run" in err and "\n" not in err
    assert contents(bases_copy) == before


def test_the_bases_of_an_installed_package_are_only_read(bases_copy, monkeypatch, capsys):
    """Where a wheel put the bases, ship, park and table refuse in one line and write nothing
    (tests/test_wheel.py parks in a real installed package)."""
    monkeypatch.setattr("paco.bases._PACKAGED", bases_copy)
    before = contents(bases_copy)
    for args in (["park", "some-run"], ["table"],
                 ["ship", "some-run", "--name", "quick", "--command", "c", "--description", "d"]):
        assert bases_main(args) == 2, args
        err = capsys.readouterr().err.strip()
        assert f"installed package ({bases_copy} holds a read-only copy" in err and "\n" not in err
    assert contents(bases_copy) == before


def test_the_checkpoint_format_imports_nothing_above_it():
    """The layers: paco.checkpoint (the format) under paco.run_folder under paco.bases."""
    code = ("import sys, paco.checkpoint, paco.rng; "
            "print([m for m in ('paco.run_folder', 'paco.bases') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    code = "import sys, paco.run_folder; print('paco.bases' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
