"""``env.vector_strategy = worker``: every training env in one child process. It steps exactly
what a ``sync`` vector env steps, so runs give the same numbers; a failing child is one clear
error; the child is gone after close."""

from dataclasses import replace

import numpy as np
import pytest
from test_overlap import assert_same_state, final_state, small_config

from paco.config import preset, validate
from paco.env_worker import WorkerVectorEnv
from paco.envs import (
    env_rng_state,
    make_vector_env,
    restore_env_rng_state,
    step_success,
    task_list,
    true_next_obs,
)
from paco.errors import PacoError
from paco.train import train


def _env_config(strategy: str):
    env = preset("smoke").env
    return replace(env, vector_strategy=strategy)


def test_worker_steps_the_same_episodes_as_sync_envs():
    runs = {}
    for strategy in ("sync", "worker"):
        env = _env_config(strategy)
        envs = make_vector_env(task_list(env), env, seed=3)
        assert isinstance(envs, WorkerVectorEnv) == (strategy == "worker")
        rng = np.random.default_rng(0)
        obs, _ = envs.reset(seed=[5, 6])
        steps = [obs]
        # past an episode's end, so the same-step autoreset and final_obs are compared too
        for _ in range(env.episode_length + 3):
            obs, reward, terminated, truncated, info = envs.step(
                rng.uniform(-1, 1, (envs.num_envs, 4)).astype(np.float32))
            steps += [obs, true_next_obs(obs, info), reward, terminated, truncated,
                      step_success(info, envs.num_envs)]
        runs[strategy] = (steps, json_state := env_rng_state(envs))
        assert json_state
        envs.close()
    for a, b in zip(runs["sync"][0], runs["worker"][0], strict=True):
        np.testing.assert_array_equal(a, b)
    assert runs["sync"][1] == runs["worker"][1]


def test_worker_restores_env_random_state():
    env = _env_config("worker")
    envs = make_vector_env(task_list(env), env, seed=0)
    envs.reset(seed=[1, 2])
    saved = env_rng_state(envs)
    first, _ = envs.reset()
    restore_env_rng_state(envs, saved)
    again, _ = envs.reset()
    envs.close()
    np.testing.assert_array_equal(first, again)


@pytest.mark.parametrize("overlap", [False, True])
def test_a_run_with_the_worker_matches_one_with_sync_envs(tmp_path, overlap):
    states = {}
    for strategy in ("sync", "worker"):
        cfg = small_config(overlap, save_buffer=True)
        cfg = replace(cfg, env=replace(cfg.env, vector_strategy=strategy))
        train(cfg, tmp_path / strategy, progress=False)
        states[strategy] = final_state(tmp_path / strategy)
    assert_same_state(states["sync"], states["worker"])


def test_an_error_in_the_child_is_one_paco_error_and_the_envs_close():
    env = _env_config("worker")
    envs = make_vector_env(task_list(env), env, seed=0)
    envs.reset(seed=[1, 2])
    with pytest.raises(PacoError, match="failed while stepping the envs"):
        envs.step(np.zeros((envs.num_envs, 3), dtype=np.float32))  # 3 of 4 action dims
    process = envs._process
    envs.close()
    assert not process.is_alive()


def test_a_child_that_cannot_build_its_envs_says_so():
    def broken():
        raise ValueError("no such env here")

    with pytest.raises(PacoError, match="starting the envs(.|\n)*no such env here"):
        WorkerVectorEnv([broken])


def test_the_worker_strategy_is_a_valid_setting_and_eval_envs_stay_in_process():
    env = _env_config("worker")
    evaluation = make_vector_env(task_list(env), env, seed=0, planned=True)
    assert not isinstance(evaluation, WorkerVectorEnv)
    evaluation.close()
    cfg = preset("smoke")
    with pytest.raises(PacoError, match="sync, async or worker"):
        validate(replace(cfg, env=replace(cfg.env, vector_strategy="threads")))
