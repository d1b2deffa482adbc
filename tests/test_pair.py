"""`paco.pair.in_pair`: the twin critics' passes side by side on two threads. The update's
numbers do not depend on whether a second CPU is there; the second thread works under the
caller's autograd modes; its errors reach the caller."""

import contextlib
import os
import threading
from dataclasses import replace

import pytest
import torch

from paco.bench.common import make_agent, random_batch, size_config
from paco.pair import in_pair

CPUS = sorted(os.sched_getaffinity(0))
needs_two_cpus = pytest.mark.skipif(len(CPUS) < 2, reason="needs a second CPU")


@contextlib.contextmanager
def on_cpus(cpus):
    """This process (all its threads) restricted to ``cpus`` inside the block."""
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cpus)
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def trained_state(extreme_test: str, cpus) -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    cfg = size_config("tiny")
    cfg = replace(cfg, agent=replace(cfg.agent, extreme_test=extreme_test))
    agent = make_agent(cfg, "paco", torch.device("cpu"))
    with on_cpus(cpus):
        for step in range(6):
            agent.update(random_batch(agent.num_tasks, 16, seed=step))
    return {k: v.clone() for k, v in agent.state_dict().items()}


@needs_two_cpus
@pytest.mark.parametrize("extreme_test", ["split", "total"])
def test_updates_give_the_same_bits_on_one_cpu_and_on_two(extreme_test):
    one, two = trained_state(extreme_test, CPUS[:1]), trained_state(extreme_test, CPUS)
    assert one.keys() == two.keys()
    for key in one:
        assert torch.equal(one[key], two[key]), key
    fresh = make_agent(size_config("tiny"), "paco", torch.device("cpu")).state_dict()
    assert not torch.equal(one["critic.q2.layers.0.weight"], fresh["critic.q2.layers.0.weight"])


@needs_two_cpus
def test_the_second_critic_runs_under_the_callers_autograd_modes():
    agent = make_agent(size_config("tiny"), "paco", torch.device("cpu"))
    batch = random_batch(agent.num_tasks, 4)
    args = (batch["obs"], batch["action"], agent.composition)
    q1, q2 = agent.critic(*args)
    assert q1.requires_grad and q2.requires_grad
    with torch.no_grad():
        q1, q2 = agent.critic(*args)
    assert not q1.requires_grad and not q2.requires_grad
    with torch.inference_mode():
        q1, q2 = agent.critic(*args)
    assert q1.is_inference() and q2.is_inference()


@needs_two_cpus
def test_in_pair_runs_the_second_on_another_thread_and_returns_both_in_order():
    here = threading.get_ident()
    first, second = in_pair(threading.get_ident, threading.get_ident, torch.device("cpu"))
    assert first == here and second != here
    with on_cpus(CPUS[:1]):
        assert in_pair(threading.get_ident, threading.get_ident,
                       torch.device("cpu")) == (here, here)


def test_an_error_in_the_second_reaches_the_caller_after_the_first_ran():
    ran = []

    def fails():
        raise ValueError("second failed")

    with pytest.raises(ValueError, match="second failed"):
        in_pair(lambda: ran.append("first"), fails, torch.device("cpu"))
    assert ran == ["first"]
