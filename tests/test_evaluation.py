"""Planned evaluation episodes: seeds that choose them, resumes that evaluate the same ones,
and the count of distinct episodes behind every table (real Meta-World envs, real runs)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from paco.cli import main
from paco.config import EnvConfig, preset
from paco.envs import PlannedEpisodes, make_vector_env
from paco.evaluate import NUM_GOALS, format_table, plan_episodes, training_plan
from paco.train import train


def test_a_plan_draws_goals_without_replacement_and_repeats_from_its_seed():
    plan = plan_episodes((1,), 50, "random")
    assert sorted(plan.goals) == list(range(NUM_GOALS)) and plan.distinct == 50
    assert plan == plan_episodes((1,), 50, "random")
    assert plan_episodes((1,), 20, "random").goals == plan.goals[:20]
    assert plan_episodes((2,), 20, "random").goals != plan.goals[:20]
    assert plan_episodes((1,), 60, "random").distinct == 50  # past 50 the goals cycle
    avoid = plan.goals[:10]
    fresh = plan_episodes((1,), 40, "random", avoid=avoid)
    assert not set(fresh.goals) & set(avoid) and fresh.distinct == 40


def test_fixed_goals_are_one_distinct_episode_unless_the_start_is_varied():
    assert plan_episodes((1,), 10, "fixed").distinct == 1
    noisy = plan_episodes((1,), 10, "fixed", init_noise=0.01)
    assert noisy.distinct == 10 and noisy.offsets.shape == (10, 3)
    assert np.abs(noisy.offsets).max() <= 0.01 and len(np.unique(noisy.offsets[:, 0])) == 10
    assert training_plan(0, 300, 5, "random") == training_plan(0, 300, 5, "random")
    assert training_plan(0, 300, 5, "random") != training_plan(0, 600, 5, "random")
    assert "1 distinct" in format_table(["reach-v3"], np.ones(1), np.ones(1), 1, 10)


def episode_starts(envs, plan, warmup_resets: int = 0) -> np.ndarray:
    """The first observation of each planned episode of a one-task env (hand xyz first,
    goal xyz last), after ``warmup_resets`` resets that move the env's own goal generator."""
    for _ in range(warmup_resets):
        envs.reset()
    starts = []
    envs.call("plan_episodes", plan.goals, plan.offsets)
    obs, _ = envs.reset(seed=[0])
    for _ in range(plan.episodes):
        starts.append(obs[0].copy())
        for _ in range(5):
            obs, *_ = envs.step(np.zeros((1, 4)))
    return np.stack(starts)


def test_planned_episodes_have_the_planned_goals_whatever_the_envs_history():
    cfg = EnvConfig(tasks=("reach-v3",), episode_length=5)
    envs = make_vector_env(["reach-v3"], cfg, seed=0, planned=True)
    plan = replace(plan_episodes((3,), 3, "random"), goals=(4, 9, 4))
    starts = episode_starts(envs, plan)
    np.testing.assert_array_equal(starts, episode_starts(envs, plan, warmup_resets=3))
    goal = starts[:, -3:]
    assert np.array_equal(goal[0], goal[2]) and not np.array_equal(goal[0], goal[1])
    # goal 4 is the task's fifth seeded goal, as an env set to it has it
    single = make_vector_env(["reach-v3"], replace(cfg, goals="fixed"), seed=0)
    tasks = single.get_attr("tasks")[0]
    single.call("set_task", tasks[4])
    np.testing.assert_allclose(single.reset()[0][0, -3:], goal[0])
    envs.close()
    single.close()


def test_init_noise_moves_the_hand_start_and_nothing_else():
    cfg = EnvConfig(tasks=("reach-v3",), goals="fixed", episode_length=5)
    envs = make_vector_env(["reach-v3"], cfg, seed=0, planned=True)
    still = episode_starts(envs, plan_episodes((1,), 3, "fixed"))
    moved = episode_starts(envs, plan_episodes((1,), 3, "fixed", init_noise=0.02))
    assert np.allclose(still[0], still[1]) and np.allclose(still[:, -3:], moved[:, -3:])
    hand_shift = np.abs(moved[:, :3] - still[:, :3]).max(axis=1)
    assert (hand_shift > 1e-4).all() and (hand_shift < 0.03).all()
    envs.close()
    assert isinstance(make_vector_env(["reach-v3"], cfg, 0, planned=True).envs[0], PlannedEpisodes)


def eval_json(capsys, *argv: str) -> dict:
    capsys.readouterr()
    assert main(["eval", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_eval_seed_chooses_the_episodes(smoke_run, capsys):
    run = str(smoke_run.run_dir)
    one = eval_json(capsys, "--checkpoint", run, "--episodes", "20", "--seed", "1")
    two = eval_json(capsys, "--checkpoint", run, "--episodes", "20", "--seed", "2")
    again = eval_json(capsys, "--checkpoint", run, "--episodes", "20", "--seed", "1")
    assert one == again
    assert one["mean_return"] != two["mean_return"]
    assert one["distinct_episodes"] == 20 and one["seed"] == 1
    assert set(one["mean_return"]) == set(smoke_run.tasks)


TASKS = ("drawer-close-v3", "reach-v3")


def scenario(total_steps: int, save_buffer: bool):
    """Smoke-size drawer-close and reach, seed 4, 2 episodes per evaluation: its mean success
    varies from one evaluation to the next (0, 0.5, 0, 0)."""
    cfg = preset("smoke")
    return replace(cfg, env=replace(cfg.env, tasks=TASKS), seed=4, eval_every=100,
                   eval_episodes=2, save_buffer=save_buffer, total_steps=total_steps)


@pytest.fixture
def planned_goals(monkeypatch):
    """Every plan the evaluation envs are given, in order (the real method still runs)."""
    seen: list[tuple[int, ...]] = []
    original = PlannedEpisodes.plan_episodes

    def recording(self, goals, offsets):
        seen.append(tuple(goals))
        return original(self, goals, offsets)

    monkeypatch.setattr(PlannedEpisodes, "plan_episodes", recording)
    return seen


def metrics(run) -> list[dict[str, str]]:
    import csv

    with open(run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


EVALUATED = ("env_steps", "mean_success", "success_drawer-close-v3", "success_reach-v3",
             "return_drawer-close-v3", "return_reach-v3", "eval_distinct_episodes")


@pytest.mark.parametrize("save_buffer", [True, False])
def test_a_resumed_run_evaluates_the_episodes_of_the_uninterrupted_one(
        tmp_path, planned_goals, save_buffer):
    whole = tmp_path / "whole"
    train(scenario(400, save_buffer), whole, progress=False)
    uninterrupted = list(planned_goals)
    planned_goals.clear()
    half = tmp_path / "half"
    train(scenario(200, save_buffer), half, progress=False)
    train(scenario(400, save_buffer), half, resume=True, progress=False)
    assert planned_goals == uninterrupted and len(set(uninterrupted)) == 4
    rows = [[r[k] for k in EVALUATED] for r in metrics(whole)]
    assert len({r[1] for r in rows}) > 1  # success varies, so equal rows say something
    if save_buffer:  # it trains exactly as the uninterrupted run: every evaluated number agrees
        assert [[r[k] for k in EVALUATED] for r in metrics(half)] == rows
    assert {r[-1] for r in rows} == {"2"}
