"""Real short runs through `paco train`: run folder, checkpoints, paco.load, resume."""

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import paco
from paco.checkpoint import read_checkpoint, run_checkpoints
from paco.config import VARIANTS, preset
from paco.train import train


def read_metrics(run_dir):
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_smoke_run_writes_a_complete_run_folder(smoke_run):
    run = smoke_run.run_dir
    saved = json.loads((run / "config.json").read_text())
    assert saved["tasks"] == ["reach-v3", "push-v3"] and saved["seed"] == 0
    assert set(saved["versions"]) >= {"paco", "torch", "metaworld", "mujoco", "cpu"}
    assert saved["versions"]["cpu"] not in ("", "unknown")  # the kind of CPU the run was made on
    assert saved["metaworld"]["reward_function_version"] == "v2"
    assert saved["metaworld"]["max_episode_steps"] == 50
    agent = saved["config"]["agent"]
    assert (agent["network"], agent["extreme_loss"]) == ("compositional", "mask_reset")
    rows = read_metrics(run)
    assert [int(r["env_steps"]) for r in rows] == [200, 400]
    for col in ("mean_success", "success_reach-v3", "success_push-v3", "critic_loss",
                "alpha_reach-v3", "extreme_push-v3", "steps_per_s"):
        assert col in rows[0]
    for r in rows:
        s = [float(r["success_reach-v3"]), float(r["success_push-v3"])]
        assert all(0 <= x <= 1 for x in s)
        assert float(r["mean_success"]) == pytest.approx(np.mean(s))
    ckpt = read_checkpoint(run_checkpoints(run)[-1])
    assert ckpt["env_steps"] == 400 and ckpt["tasks"] == ["reach-v3", "push-v3"]
    assert {"agent", "optimizers", "rng", "config", "versions", "updates"} <= set(ckpt)
    assert set(ckpt["optimizers"]) == {"actor", "critic", "alpha", "composition"}


def test_a_run_records_the_git_commit_it_was_made_with(smoke_run):
    root = Path(paco.__file__).resolve().parents[1]
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                          text=True)
    recorded = json.loads((smoke_run.run_dir / "config.json").read_text())["versions"]
    if head.returncode != 0:  # not a git checkout: nothing to record
        assert recorded["paco_commit"] == "unknown"
    else:
        assert recorded["paco_commit"].removesuffix("+dirty") == head.stdout.strip()


def test_load_reproduces_the_trained_policy(smoke_run, capsys):
    policy = paco.load(smoke_run.run_dir)
    agent = smoke_run.agent
    assert policy.tasks == ["reach-v3", "push-v3"] and policy.num_groups == 2
    assert torch.equal(policy.composition, agent.composition.detach())
    obs = np.random.default_rng(0).normal(size=(8, 39)).astype(np.float32)
    for t, task in enumerate(policy.tasks):
        with torch.inference_mode():  # the trained agent's acting path (its ordered compose)
            expected = agent.actor.deterministic(torch.from_numpy(obs), agent.composition[t])
        np.testing.assert_array_equal(policy.act(obs, task), expected.numpy())
    capsys.readouterr()
    assert policy.act(obs[0], "push-v2").shape == (4,)  # alias, single observation
    policy.act(obs[0], "push-v2")
    assert capsys.readouterr().err.count("push-v2 is the paper's Meta-World V2 name") == 1
    with pytest.raises(paco.errors.PacoError, match="shape"):
        policy.act(obs[:, :10], 0)
    with pytest.raises(paco.errors.PacoError, match="not in this checkpoint"):
        policy.act(obs, "drawer-open-v3")


def test_seeds_make_runs_repeatable(tmp_path, smoke_run):
    again = train(preset("smoke"), tmp_path / "again", progress=False)
    a, b = read_metrics(smoke_run.run_dir), read_metrics(again.run_dir)
    for col in ("mean_success", "critic_loss", "actor_loss", "alpha_mean"):
        assert [r[col] for r in a] == [r[col] for r in b]
    assert torch.equal(again.agent.composition, smoke_run.agent.composition)


def test_interrupted_run_resumes_without_lost_or_duplicated_rows(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "paco.cli", "train", "--preset", "smoke", "--steps", "1200",
           "--eval-every", "200", "--run-dir", str(run), "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and len(run_checkpoints(run)) < 2:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err.decode()
    stopped = read_checkpoint(run_checkpoints(run)[-1])["env_steps"]
    assert 0 < stopped < 1200
    assert "--resume" in err.decode()
    resumed = subprocess.run([sys.executable, "-m", "paco.cli", "train", "--resume", str(run),
                              "--no-progress"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    steps = [int(r["env_steps"]) for r in read_metrics(run)]
    assert steps == list(range(200, 1201, 200))
    assert read_checkpoint(run_checkpoints(run)[-1])["env_steps"] == 1200
    assert len(json.loads((run / "config.json").read_text())["resumed"]) == 1
    curves = EventAccumulator(str(run / "tb"))  # the training curves go on, each step once
    curves.Reload()
    assert [e.step for e in curves.Scalars("success/mean")] == steps
    for tag in curves.Tags()["scalars"]:
        tag_steps = [e.step for e in curves.Scalars(tag)]
        assert tag_steps == sorted(set(tag_steps)) and tag_steps[-1] == 1200, tag


def test_finished_run_can_be_trained_further(tmp_path, smoke_run):
    cfg = preset("smoke")
    run = tmp_path / "longer"
    train(cfg, run, progress=False)
    from dataclasses import replace

    # as an older paco wrote it: without the per-task critic-loss columns
    old = pd.read_csv(run / "metrics.csv")
    old.drop(columns=[c for c in old if c.startswith("critic_loss_")]).to_csv(
        run / "metrics.csv", index=False)
    result = train(replace(cfg, total_steps=600), run, resume=True, progress=False)
    assert result.env_steps == 600
    rows = read_metrics(run)
    assert [int(r["env_steps"]) for r in rows] == [200, 400, 600]
    assert rows[0]["critic_loss_reach-v3"] == "" and float(rows[2]["critic_loss_reach-v3"]) > 0


@pytest.mark.parametrize("variant", ["maskout", "vanilla", "mtsac"])
def test_every_variant_trains(tmp_path, variant):
    from dataclasses import replace

    cfg = preset("smoke")
    cfg = replace(cfg, total_steps=200, agent=replace(cfg.agent, **VARIANTS[variant]))
    result = train(cfg, tmp_path / variant, progress=False)
    assert result.env_steps == 200
    policy = paco.load(tmp_path / variant)
    assert policy.env_steps == 200
    assert policy.act(np.zeros((3, 39)), "reach-v3").shape == (3, 4)
    if variant == "mtsac":
        assert torch.equal(policy.composition, torch.eye(2))


def test_rng_state_round_trips_every_stream():
    """A resume continues torch's, NumPy's and Python's streams (and CUDA's on a GPU)."""
    import random

    from paco.rng import restore_rng, rng_state

    np_rng = np.random.default_rng(3)
    if torch.cuda.is_available():
        torch.zeros(1, device="cuda")  # initialise CUDA so that its stream is saved
    state = rng_state(np_rng)
    assert ("cuda" in state) == torch.cuda.is_available()

    def draws() -> list[float]:
        out = [torch.rand(1).item(), float(np_rng.random()), random.random()]
        if torch.cuda.is_available():
            out.append(torch.rand(1, device="cuda").item())
        return out

    first = draws()
    restore_rng(state, np_rng)
    assert draws() == first
