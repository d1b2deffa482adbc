"""Meta-World settings: goal settings, success counting, task lists (real environments)."""

import gymnasium as gym
import numpy as np
import pytest

from paco.config import EnvConfig
from paco.envs import (
    BENCHMARKS,
    make_task_env,
    make_vector_env,
    resolve_task,
    short_name,
    step_success,
    task_goals,
    task_list,
)
from paco.errors import PacoError
from paco.evaluate import evaluate_planned, plan_episodes


def goals_over_episodes(goals: str, episodes: int = 4) -> list[np.ndarray]:
    env_cfg = EnvConfig(tasks=("reach-v3",), goals=goals, episode_length=5)
    envs = make_vector_env(["reach-v3"], env_cfg, seed=0)
    seen = []
    obs, _ = envs.reset(seed=1)
    for _ in range(episodes):
        seen.append(obs[0, -3:].copy())  # the goal position, observable in MT benchmarks
        for _ in range(5):
            obs, *_ = envs.step(np.zeros((1, 4)))
    envs.close()
    return seen


@pytest.mark.parametrize("goals", ["random", "fixed"])
def test_paco_builds_the_env_that_gym_make_builds(goals):
    """Step for step the env of Meta-World's own entry point, over episodes and resets, and
    the goals are drawn once per (task, seed)."""
    env_cfg = EnvConfig(tasks=("door-close-v3",), goals=goals, episode_length=40)
    ours = make_task_env("door-close-v3", env_cfg, seed=7)
    theirs = gym.make("Meta-World/MT1", env_name="door-close-v3", seed=7, max_episode_steps=40,
                      reward_function_version="v2", terminate_on_success=False,
                      disable_env_checker=True)
    if goals == "fixed":
        theirs.get_wrapper_attr("toggle_sample_tasks_on_reset")(False)
        theirs.unwrapped.set_task(theirs.get_wrapper_attr("tasks")[0])
    actions = np.random.default_rng(0).uniform(-1, 1, (130, 4)).astype(np.float32)
    trajectories = []
    for env in (ours, theirs):
        obs, _ = env.reset(seed=11)
        steps = [obs]
        for a in actions:
            obs, r, term, trunc, info = env.step(a)
            steps.append(np.concatenate([obs, [r, term, trunc, info["success"]]]))
            if term or trunc:
                steps.append(env.reset()[0])
        trajectories.append(np.concatenate(steps))
    np.testing.assert_array_equal(*trajectories)
    assert task_goals("door-close-v3", 7) is task_goals("door-close-v3", 7)


def test_fixed_goals_stay_and_random_goals_change():
    fixed = goals_over_episodes("fixed")
    assert all(np.array_equal(g, fixed[0]) for g in fixed)
    rand = goals_over_episodes("random")
    assert len({tuple(g) for g in rand}) > 1


def test_episode_length_and_success_from_final_info():
    env_cfg = EnvConfig(tasks=("reach-v3", "push-v3"), episode_length=7)
    envs = make_vector_env(["reach-v3", "push-v3"], env_cfg, seed=0)
    envs.reset(seed=0)
    for _ in range(7):
        _, _, term, trunc, info = envs.step(np.zeros((2, 4)))
    assert trunc.all() and not term.any()
    assert "final_info" in info  # the last step's info moved there on autoreset
    envs.close()
    info = {"success": np.array([0.0, 1.0, 0.0]), "_success": np.array([True, True, False]),
            "final_info": {"success": np.array([1.0, 0.0, 1.0]),
                           "_success": np.array([True, False, False])}}
    assert step_success(info, 3).tolist() == [True, True, False]


def test_evaluate_counts_success_at_any_step():
    env_cfg = EnvConfig(tasks=("reach-v3",), episode_length=150)
    envs = make_vector_env(["reach-v3"], env_cfg, seed=0, planned=True)
    plan = plan_episodes((0,), 2, "random")

    def towards_goal(obs):  # a scripted reacher: hand xyz is first in obs, goal xyz last
        move = np.clip((obs[:, -3:] - obs[:, :3]) * 30, -1, 1)
        return np.concatenate([move, np.zeros((len(obs), 1))], axis=1).astype(np.float32)

    assert evaluate_planned(towards_goal, envs, plan).success.tolist() == [1.0]
    assert evaluate_planned(lambda o: np.zeros((1, 4), np.float32), envs, plan).success.tolist() == [0.0]
    envs.close()


def test_task_lists_and_names():
    assert len(BENCHMARKS["mt10"]) == 10 and len(BENCHMARKS["mt50"]) == 50
    assert task_list(EnvConfig()) == BENCHMARKS["mt10"]
    assert task_list(EnvConfig(tasks=("door-open-v2",))) == ("door-open-v3",)
    assert short_name("drawer-open-v3") == "drawer-open"
    with pytest.raises(PacoError, match="did you mean reach-v3"):
        resolve_task("raech-v3")


def test_drawer_open_weights_reweight_the_two_v2_terms_of_its_reward():
    """Meta-World's drawer-open reward is 5 (caging + opening); with weights (a, b) paco's is
    5 (a caging + b opening), step for step along the scripted policy's pull (both terms move),
    and the episode itself (observations, success) is unchanged."""
    from metaworld.policies import SawyerDrawerOpenV3Policy

    policy = SawyerDrawerOpenV3Policy()
    runs = {}
    for weights in ((1.0, 1.0), (0.4, 1.6)):
        cfg = EnvConfig(tasks=("drawer-open-v3",), goals="fixed", episode_length=120,
                        drawer_open_weights=weights)
        env = make_task_env("drawer-open-v3", cfg, seed=3)
        obs, _ = env.reset(seed=0)
        rows = []
        for _ in range(120):
            obs, reward, *_, info = env.step(policy.get_action(obs))
            rows.append((obs.copy(), reward, info["grasp_reward"], info["in_place_reward"],
                         info["success"]))
        runs[weights] = rows
    plain, weighted = runs[(1.0, 1.0)], runs[(0.4, 1.6)]
    caging = np.array([r[2] for r in plain])
    opening = np.array([r[3] for r in plain])
    assert np.ptp(caging) > 0.1 and np.ptp(opening) > 0.5 and plain[-1][4] == 1.0
    np.testing.assert_allclose([r[1] for r in plain], 5 * (caging + opening), rtol=1e-12)
    np.testing.assert_allclose([r[1] for r in weighted], 5 * (0.4 * caging + 1.6 * opening),
                               rtol=1e-12)
    np.testing.assert_array_equal(np.stack([r[0] for r in plain]),
                                  np.stack([r[0] for r in weighted]))


@pytest.mark.parametrize(("setting", "message"), [
    ("env.drawer_open_weights=1", "must be two numbers >= 0"),
    ("env.drawer_open_weights=-1,2", "must be two numbers >= 0"),
])
def test_bad_drawer_open_weights_are_refused_in_one_line(setting, message, tmp_path, capsys):
    """``paco train`` exits with 2 and one line naming the setting, before any run folder."""
    from paco.cli import main

    for sets in ([setting], ["env.drawer_open_weights=0.4,1.6", "env.reward_version=v1"]):
        args = ["train", "--preset", "smoke", "--run-dir", str(tmp_path / "run"), "--no-progress"]
        assert main(args + [x for s in sets for x in ("--set", s)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err
        assert (message if sets == [setting] else "needs env.reward_version v2") in err
        assert not (tmp_path / "run").exists()
