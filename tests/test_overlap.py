"""``overlap_collection``: the envs step while the agent updates. Which update's actor acts and
which steps each update draws from, with and without it; that the worker thread and the async
envs' processes give the same numbers; and that an overlapped run resumes exactly."""

import json
import os
from dataclasses import replace

import pytest
import torch

from paco.checkpoint import read_checkpoint, run_checkpoints
from paco.config import preset, validate
from paco.envs import task_list
from paco.run_folder import METRICS_FILE
from paco.train import _Trainer, train

EXPLORE = 5
VSTEPS = 20


def small_config(overlap: bool, **changes):
    """The smoke preset, acting with the policy from the first step (so every step's actor is
    the agent's), learning from vector step ``EXPLORE``."""
    cfg = preset("smoke")
    return validate(replace(cfg, total_steps=VSTEPS * 2, exploration_steps=EXPLORE,
                            warmup_actions="policy", eval_every=VSTEPS * 2,
                            overlap_collection=overlap, **changes))


def recorded_run(tmp_path, overlap: bool) -> list[tuple]:
    """Train a run and return, in order, ("act", vector step, updates done) for every action
    drawn and ("sample", vector step, transitions per task in the buffer) for every batch."""
    cfg = small_config(overlap)
    tasks = list(task_list(cfg.env))
    trainer = _Trainer(cfg, tmp_path, tasks, torch.device("cpu"), None, False, progress=False,
                       fault=None, timings=None)
    events: list[tuple] = []
    explore, sample = trainer.agent.explore, trainer.buffer.sample

    def recording_explore(obs, rng):
        events.append(("act", trainer.vstep, trainer.updates))
        return explore(obs, rng)

    def recording_sample(per_task, generator=None):
        events.append(("sample", trainer.vstep, trainer.buffer.size))
        return sample(per_task, generator)

    trainer.agent.explore, trainer.buffer.sample = recording_explore, recording_sample
    trainer.run()
    return events


@pytest.mark.parametrize("overlap", [False, True])
def test_which_update_acted_and_which_steps_each_update_drew_from(tmp_path, overlap):
    events = recorded_run(tmp_path, overlap)
    expected = []
    for t in range(VSTEPS):
        expected.append(("act", t, max(0, t - EXPLORE + 1)))  # the same actors either way
        if t >= EXPLORE - 1:
            # without overlap the update after step t draws from steps 0..t; with it, the
            # update beside step t draws from steps 0..t-1 only
            expected.append(("sample", t, t) if overlap else ("sample", t + 1, t + 1))
    assert events == expected


def final_state(run):
    """metrics.csv without its timing columns, and the last checkpoint's agent and buffer."""
    rows = [line.split(",") for line in (run / METRICS_FILE).read_text().splitlines()]
    keep = [i for i, name in enumerate(rows[0]) if not name.startswith(
        ("seconds_", "steps_per_s", "interval_steps_per_s", "peak_rss_mib"))]
    ckpt = read_checkpoint(run_checkpoints(run)[-1])
    return [[row[i] for i in keep] for row in rows], ckpt["agent"], ckpt["buffer"]["data"]


def assert_same_state(a, b):
    (rows_a, agent_a, buffer_a), (rows_b, agent_b, buffer_b) = a, b
    assert rows_a == rows_b
    assert agent_a.keys() == agent_b.keys() and buffer_a.keys() == buffer_b.keys()
    for key in agent_a:
        assert torch.equal(agent_a[key], agent_b[key]), key
    for key in buffer_a:
        assert torch.equal(buffer_a[key], buffer_b[key]), key


def test_thread_and_async_processes_train_alike_and_unlike_no_overlap(tmp_path):
    runs = {}
    for name, overlap, strategy in [("thread", True, "sync"), ("processes", True, "async"),
                                    ("in_turn", False, "sync")]:
        cfg = small_config(overlap, save_buffer=True)
        cfg = replace(cfg, env=replace(cfg.env, vector_strategy=strategy))
        train(cfg, tmp_path / name, progress=False)
        runs[name] = final_state(tmp_path / name)
    assert_same_state(runs["thread"], runs["processes"])
    # same transitions collected before the first update, different agents after it
    assert torch.equal(runs["thread"][2]["obs"][:, :EXPLORE], runs["in_turn"][2]["obs"][:, :EXPLORE])
    assert not torch.equal(runs["thread"][1]["critic.q1.layers.0.weight"],
                           runs["in_turn"][1]["critic.q1.layers.0.weight"])


def test_an_overlapped_run_resumed_from_its_checkpoint_matches_one_uninterrupted(tmp_path):
    half = 2 * preset("smoke").env.episode_length  # env steps: checkpoints on episode ends
    cfg = replace(small_config(True, save_buffer=True), total_steps=2 * half, eval_every=half)
    train(cfg, tmp_path / "whole", progress=False)
    train(replace(cfg, total_steps=half), tmp_path / "halves", progress=False)
    train(cfg, tmp_path / "halves", resume=True, progress=False)
    assert_same_state(final_state(tmp_path / "whole"), final_state(tmp_path / "halves"))


def test_bench_train_case_runs_pinned_to_one_core_and_free_side_by_side(capsys):
    from paco.cli import main

    assert main(["bench", "--case", "train", "--size", "tiny", "--json", "--no-tensorboard"]) == 0
    (result,) = json.loads(capsys.readouterr().out)
    cores, allowed = result["cores"], len(os.sched_getaffinity(0))
    assert set(cores) == {"one_core", "all_cores", "one_core_overlap", "all_cores_overlap"}
    assert [cores[s]["cpus"] for s in ("one_core", "one_core_overlap")] == [1, 1]
    assert [cores[s]["cpus"] for s in ("all_cores", "all_cores_overlap")] == [allowed, allowed]
    assert all(v["env_steps_per_s"] > 0 and v["cores_used"] > 0 for v in cores.values())
    # a process held to one CPU cannot keep more than one core busy
    assert cores["one_core"]["cores_used"] <= 1.02 and cores["one_core_overlap"]["cores_used"] <= 1.02
    # the tiny case runs one round, so each speedup is the ratio of its two sides' speeds
    speedup = result["speedup_on_all_cores"]
    assert speedup["in_turn"] == pytest.approx(cores["all_cores"]["env_steps_per_s"]
                                               / cores["one_core"]["env_steps_per_s"])
    assert speedup["overlap"] == pytest.approx(cores["all_cores_overlap"]["env_steps_per_s"]
                                               / cores["one_core_overlap"]["env_steps_per_s"])
    assert speedup["overlap_over_in_turn_on_one"] == pytest.approx(
        cores["all_cores_overlap"]["env_steps_per_s"] / cores["one_core"]["env_steps_per_s"])
