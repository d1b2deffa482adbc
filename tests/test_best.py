"""The best checkpoint of a run: kept beside the newest, through kills and resumes, and asked
for with --best by eval, extend, analyze and paco.load (real short runs, no mocks)."""

from __future__ import annotations

import csv
import json
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import paco
from analysis.loader import load_checkpoints
from paco.bases import latest_run, resolve_checkpoint
from paco.checkpoint import (
    BEST_CHECKPOINT,
    best_checkpoint,
    checkpoint_name,
    is_new_best,
    read_best,
    read_checkpoint,
    run_checkpoints,
    save_best,
)
from paco.cli import main
from paco.config import EVAL_SEED, TrainConfig, preset
from paco.errors import PacoError
from paco.train import train

TASKS = ("drawer-close-v3", "reach-v3")
FLAGS = ["--preset", "smoke", "--tasks", ",".join(TASKS), "--seed", "4", "--eval-every", "100",
         "--eval-episodes", "2", "--save-buffer", "--no-progress"]
"""The scenario's `paco train` options, as `scenario` sets them."""


def scenario(total_steps: int) -> TrainConfig:
    """The smoke preset on drawer-close and reach, seed 4, evaluated every 100 env steps on 2
    episodes per task: its mean success goes 0, 0.5, 0, 0, rising then falling. With the
    buffer saved, a run stopped at an evaluation and resumed trains as the uninterrupted run."""
    cfg = preset("smoke")
    return replace(cfg, env=replace(cfg.env, tasks=TASKS), seed=4, eval_every=100,
                   eval_episodes=2, save_buffer=True, total_steps=total_steps)


def metrics(run: Path) -> list[dict[str, str]]:
    with open(run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def scores(run: Path) -> list[float]:
    return [float(r["mean_success"]) for r in metrics(run)]


def check_best(run: Path) -> dict:
    """best.ckpt is the last evaluation with the highest mean success in metrics.csv, stores
    that score, and holds the weights of the step checkpoint of that evaluation (if kept)."""
    rows = metrics(run)
    top = max(float(r["mean_success"]) for r in rows)
    steps = [int(r["env_steps"]) for r in rows if float(r["mean_success"]) == top][-1]
    best = read_checkpoint(best_checkpoint(run))
    assert best["best"] == {"mean_success": top, "env_steps": steps}
    assert best["env_steps"] == steps and "buffer" not in best
    step = run / "checkpoints" / checkpoint_name(steps)
    if step.exists():
        kept = read_checkpoint(step)["agent"]
        assert kept.keys() == best["agent"].keys()
        assert all(torch.equal(kept[k], best["agent"][k]) for k in kept)
    return best


def assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2 and err.count("\n") == 1 and err.startswith("paco "), err
    for needle in needles:
        assert needle in err, err


@pytest.fixture(scope="module")
def history(tmp_path_factory) -> Path:
    """The scenario's uninterrupted run, 400 env steps."""
    run = tmp_path_factory.mktemp("best") / "run"
    train(scenario(400), run, progress=False)
    assert scores(run) == [0.0, 0.5, 0.0, 0.0], "the scenario no longer rises then falls"
    return run


@pytest.fixture(scope="module")
def half(tmp_path_factory) -> Path:
    """The scenario stopped at its best evaluation, 200 env steps (copy it to resume it)."""
    run = tmp_path_factory.mktemp("best") / "half"
    train(scenario(200), run, progress=False)
    return run


def copy_of(run: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(run, tmp_path / run.name))


def test_ties_go_to_the_later_evaluation():
    best = None
    for steps, score in enumerate([0.0, 0.5, 1.0, 0.5, 1.0, 0.0]):
        if is_new_best(score, best):
            best = {"mean_success": score, "env_steps": steps}
    assert best == {"mean_success": 1.0, "env_steps": 4}
    assert not is_new_best(0.49, {"mean_success": 0.5, "env_steps": 0})


def test_a_run_that_rises_then_falls_keeps_its_best_beside_the_newest(history):
    best = check_best(history)
    assert best["env_steps"] == 200
    assert (history / "checkpoints" / checkpoint_name(200)).exists()  # so the weights were compared
    names = [p.name for p in run_checkpoints(history)]
    assert names == [checkpoint_name(s) for s in (200, 300, 400)]  # best.ckpt not among them
    assert resolve_checkpoint(history).name == checkpoint_name(400)
    assert resolve_checkpoint(history, best=True) == best_checkpoint(history)
    assert latest_run(history.parent) == history


def test_a_resumed_run_that_never_beats_the_best_leaves_it_byte_identical(history, half, tmp_path):
    run = copy_of(half, tmp_path)
    before = best_checkpoint(run).read_bytes()
    assert read_best(run) == {"mean_success": 0.5, "env_steps": 200}
    train(scenario(400), run, resume=True, progress=False)
    assert scores(run) == scores(history)  # the resumed evaluations all stayed below 0.5
    assert best_checkpoint(run).read_bytes() == before
    check_best(run)


def test_a_best_write_cut_off_by_a_kill_is_made_on_resume(half, tmp_path):
    run = copy_of(half, tmp_path)
    # As if killed after step 200's checkpoint was written and before best.ckpt was: the best
    # is still the one chosen at 100 env steps, on 0.0.
    save_best(run, read_checkpoint(run / "checkpoints" / checkpoint_name(100)), 0.0)
    train(scenario(300), run, resume=True, progress=False)
    assert check_best(run)["env_steps"] == 200


def test_a_corrupt_best_is_moved_aside_with_one_warning(half, tmp_path, capsys):
    run = copy_of(half, tmp_path)
    good = best_checkpoint(run).read_bytes()
    best_checkpoint(run).write_bytes(good[:-100])
    capsys.readouterr()
    train(scenario(300), run, resume=True, progress=False)
    warnings = [line for line in capsys.readouterr().err.splitlines() if BEST_CHECKPOINT in line]
    assert len(warnings) == 1 and warnings[0].startswith("warning: "), warnings
    assert "moved it aside" in warnings[0] and "no best checkpoint so far" in warnings[0]
    assert (run / "checkpoints" / f"{BEST_CHECKPOINT}.corrupt").read_bytes() == good[:-100]
    assert check_best(run)["env_steps"] == 200  # the resumed checkpoint's evaluation, weighed again


def test_best_survives_sigterm_and_resume(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "paco.cli", "train", *FLAGS, "--steps", "400", "--run-dir", str(run)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and (
            len(run_checkpoints(run)) < 2 or not best_checkpoint(run).exists()):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode in (143, 0), err.decode()
    assert best_checkpoint(run).exists()
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert [int(r["env_steps"]) for r in metrics(run)] == [100, 200, 300, 400]
    check_best(run)


def eval_json(capsys, *argv: str) -> tuple[dict, str]:
    capsys.readouterr()
    assert main(["eval", *argv, "--json"]) == 0
    out, err = capsys.readouterr()
    return json.loads(out), err


def test_eval_best_reports_fresh_episodes(history, capsys):
    best, err = eval_json(capsys, "--checkpoint", str(history), "--best", "--episodes", "1")
    assert best["checkpoint"] == str(best_checkpoint(history)) and best["seed"] == EVAL_SEED
    assert best["chosen_on"] == {"mean_success": 0.5, "env_steps": 200}
    assert err.count("\n") == 1 and "best checkpoint" in err and "at 200 env steps" in err
    assert "0.50" in err and "on 1 other episode per task" in err
    newest, err = eval_json(capsys, "--checkpoint", str(history), "--episodes", "1")
    assert newest["seed"] == EVAL_SEED and "chosen_on" not in newest and err == ""
    assert newest["checkpoint"].endswith(checkpoint_name(400))
    # the file itself is the same checkpoint, and gets the same treatment
    capsys.readouterr()
    assert main(["eval", "--checkpoint", str(best_checkpoint(history)), "--episodes", "1",
                 "--seed", "7"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("best checkpoint: ") and "seed 7" in out
    assert f"checkpoint: {best_checkpoint(history)}" in out


def test_eval_best_puts_the_goals_it_was_chosen_on_last(history):
    from paco.evaluate import training_plan
    from paco.policy import evaluate_policy

    best = paco.load(history, best=True)
    chosen_on = training_plan(4, 200, 2, "random").goals
    assert evaluate_policy(best, 48, EVAL_SEED).fresh == 48
    assert evaluate_policy(best, 50, EVAL_SEED).fresh == 50 - len(set(chosen_on))


def test_load_best_gives_the_best_checkpoints_actions(history):
    best = paco.load(history, best=True)
    direct = paco.load(best_checkpoint(history))
    newest = paco.load(history)
    assert best.path == direct.path == best_checkpoint(history) and best.env_steps == 200
    assert best.selection == direct.selection == {"mean_success": 0.5, "env_steps": 200}
    assert newest.selection is None and newest.env_steps == 400
    obs = np.random.default_rng(0).normal(size=(8, 39)).astype(np.float32)
    for task in TASKS:
        np.testing.assert_array_equal(best.act(obs, task), direct.act(obs, task))
        assert not np.array_equal(best.act(obs, task), newest.act(obs, task))


def test_best_on_a_run_without_one_or_on_a_file_is_one_line(history, tmp_path, capsys):
    old = tmp_path / "old"  # a run folder without a best checkpoint
    shutil.copytree(history, old)
    best_checkpoint(old).unlink()
    file = str(best_checkpoint(history))
    for argv in (["eval", "--checkpoint", str(old), "--best"],
                 ["extend", "--checkpoint", str(old), "--best", "--new-task", "reach-wall-v3"],
                 ["analyze", "--heatmap", "--checkpoint", str(old), "--best"]):
        capsys.readouterr()
        assert_one_line_error(main(argv), capsys.readouterr().err, f"{old} has no {BEST_CHECKPOINT}",
                              "drop --best")
    capsys.readouterr()
    code = main(["eval", "--checkpoint", file, "--best"])
    assert_one_line_error(code, capsys.readouterr().err, "--best takes a run folder", file)
    code = main(["analyze", "--tables", "--runs", str(history), "--best"])
    assert_one_line_error(code, capsys.readouterr().err, "--best applies to")
    code = main(["eval", "--checkpoint", str(history), "--best", "--seed", "-1"])
    assert_one_line_error(code, capsys.readouterr().err, "--seed must be >= 0")
    with pytest.raises(PacoError, match="has no best.ckpt"):
        paco.load(old, best=True)
    with pytest.raises(PacoError, match="takes a run folder"):
        paco.load(file, best=True)
    only_best = tmp_path / "root" / "r" / "checkpoints"  # best.ckpt alone is no step checkpoint
    only_best.mkdir(parents=True)
    shutil.copy(file, only_best)
    with pytest.raises(PacoError, match="no checkpoints under"):
        latest_run(tmp_path / "root")


def test_extend_best_starts_from_the_best_checkpoint(history, tmp_path, capsys):
    out = tmp_path / "ext"
    assert main(["extend", "--checkpoint", str(history), "--best", "--out", str(out),
                 "--new-task", "reach-wall-v3", "--search-steps", "0", "--grow-groups", "0",
                 "--eval-episodes", "1", "--no-progress"]) == 0
    base = str(best_checkpoint(history))
    assert json.loads((out / "extension.json").read_text())["base_checkpoint"] == base
    assert json.loads((out / "config.json").read_text())["extended_from"] == base
    w = read_checkpoint(run_checkpoints(out)[-1])["agent"]["composition"]
    best = read_checkpoint(best_checkpoint(history))["agent"]["composition"]
    newest = read_checkpoint(run_checkpoints(history)[-1])["agent"]["composition"]
    assert torch.equal(w[:2], best) and not torch.equal(best, newest)


def test_analyze_best_draws_the_best_checkpoint(history, tmp_path, capsys):
    capsys.readouterr()
    assert main(["analyze", "--heatmap", "--checkpoint", str(history), "--best",
                 "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed == [str(tmp_path / f"heatmap_best.{s}") for s in ("png", "pdf")]
    (ck,) = load_checkpoints([history], best=True)
    assert ck.path == best_checkpoint(history) and ck.run_dir == history
    assert ck.label == f"{history.name}\nbest, at 200 env steps"
