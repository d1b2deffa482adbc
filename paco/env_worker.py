"""Every task's env in one child process, so that the envs step on a second core while this
process updates the agent (``env.vector_strategy = worker``).

gymnasium's `AsyncVectorEnv` runs one process per sub-env and makes a round trip to each on
every step; at the ``quick`` size (three tasks, about 0.3 ms per env step) those round trips
cost about as much as they save. Here one child holds a `SyncVectorEnv` of all the tasks'
envs and each vector step is one message each way. The child steps exactly the envs a
``sync`` vector env would, so a run gives the same numbers with either strategy.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any

import gymnasium as gym
import numpy as np

from paco.errors import PacoError

EnvFn = Callable[[], gym.Env]


def _serve(conn: Connection, env_fns: Sequence[EnvFn]) -> None:
    """The child's loop: build the envs, then answer ``(command, args)`` until ``close``."""
    from paco.fastpath import one_blas_thread

    # A forked child inherits the parent thread's flush-to-zero flags; it must not run
    # torch, whose thread pool does not survive a fork.
    try:
        envs = gym.vector.SyncVectorEnv(list(env_fns),
                                        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        conn.send(("ok", (envs.single_observation_space, envs.single_action_space,
                          envs.metadata)))
    except Exception:  # noqa: BLE001 - every failure goes back to the parent, then we stop
        conn.send(("error", traceback.format_exc()))
        return
    with one_blas_thread():
        while True:
            command, args = conn.recv()
            if command == "close":
                envs.close()
                conn.send(("ok", None))
                return
            try:
                if command == "call":
                    name, call_args, call_kwargs = args
                    result: Any = envs.call(name, *call_args, **call_kwargs)
                else:
                    result = getattr(envs, command)(*args[0], **args[1])
                conn.send(("ok", result))
            except Exception:  # noqa: BLE001
                conn.send(("error", traceback.format_exc()))


class WorkerVectorEnv(gym.vector.VectorEnv):
    """A vector env of one sub-env per task, all stepped by one child process.

    `step_async` sends the actions and returns at once; `step_wait` collects the step. In
    between, this process is free: `paco.replay_loop.ReplayLoop` runs the update there when
    ``overlap_collection`` is on. `reset` and `call` wait for their answer.
    """

    def __init__(self, env_fns: Sequence[EnvFn]) -> None:
        self.num_envs = len(env_fns)
        # fork, as gymnasium's AsyncVectorEnv does: spawn would re-run a user's script. The
        # child never runs torch, whose threads the parent may hold.
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        self._conn, child_conn = ctx.Pipe()
        self._process = ctx.Process(target=_serve, args=(child_conn, list(env_fns)),
                                    name="paco-envs", daemon=True)
        self._process.start()
        child_conn.close()
        self._waiting = False
        obs_space, act_space, self.metadata = self._answer("starting the envs")
        self.single_observation_space, self.single_action_space = obs_space, act_space
        self.observation_space = gym.vector.utils.batch_space(obs_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(act_space, self.num_envs)

    def _answer(self, what: str) -> Any:
        try:
            status, result = self._conn.recv()
        except EOFError:
            raise PacoError(f"the env worker process stopped while {what} "
                            f"(exit code {self._process.exitcode})") from None
        if status == "error":
            raise PacoError(f"the env worker process failed while {what}:\n{result}")
        return result

    def _ask(self, command: str, args: tuple, what: str) -> Any:
        if self._waiting:
            raise PacoError("the env worker is still stepping; call step_wait first")
        self._conn.send((command, args))
        return self._answer(what)

    def step_async(self, actions: np.ndarray) -> None:
        if self._waiting:
            raise PacoError("the env worker is already stepping; call step_wait first")
        self._conn.send(("step", ((np.asarray(actions),), {})))
        self._waiting = True

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        self._waiting = False
        return self._answer("stepping the envs")

    def step(self, actions: np.ndarray):
        self.step_async(actions)
        return self.step_wait()

    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | None = None):
        return self._ask("reset", ((), {"seed": seed, "options": options}), "resetting the envs")

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        return self._ask("call", (name, args, kwargs), f"calling {name} on the envs")

    def close_extras(self, **kwargs: Any) -> None:
        try:
            if self._waiting:
                self.step_wait()
            self._conn.send(("close", None))
            self._answer("closing the envs")
            self._process.join(timeout=10)
        except (PacoError, OSError):  # the child is gone already: nothing left to close
            pass
        if self._process.is_alive():
            self._process.kill()
        self._conn.close()
