"""`paco.pair.in_pair`: the twin critics' passes side by side on two threads. The update's
numbers do not depend on whether a second thread ran; the second thread works under the
caller's autograd modes; its errors reach the caller; timing picks the faster way."""

import os
import threading
from dataclasses import replace

import pytest
import torch

import paco.pair
from paco.bench.common import make_agent, random_batch, size_config
from paco.pair import BLOCK, TRIAL_EVERY, PairTimer, in_pair

CPUS = sorted(os.sched_getaffinity(0))
needs_two_cpus = pytest.mark.skipif(len(CPUS) < 2, reason="needs a second CPU")


@pytest.fixture
def second_thread(monkeypatch):
    """The second thread wherever there is a second CPU, whatever the load of the machine the
    tests run on."""
    monkeypatch.setattr(paco.pair, "SECOND_THREAD", "on")


def trained_state(extreme_test: str) -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    cfg = size_config("tiny")
    cfg = replace(cfg, agent=replace(cfg.agent, extreme_test=extreme_test))
    agent = make_agent(cfg, "paco", torch.device("cpu"))
    for step in range(6):
        agent.update(random_batch(agent.num_tasks, 16, seed=step))
    return {k: v.clone() for k, v in agent.state_dict().items()}


@needs_two_cpus
@pytest.mark.parametrize("extreme_test", ["split", "total"])
def test_updates_give_the_same_bits_with_and_without_the_second_thread(extreme_test,
                                                                       monkeypatch):
    monkeypatch.setattr(paco.pair, "SECOND_THREAD", "off")
    one = trained_state(extreme_test)
    monkeypatch.setattr(paco.pair, "SECOND_THREAD", "on")
    two = trained_state(extreme_test)
    assert one.keys() == two.keys()
    for key in one:
        assert torch.equal(one[key], two[key]), key
    fresh = make_agent(size_config("tiny"), "paco", torch.device("cpu")).state_dict()
    assert not torch.equal(one["critic.q2.layers.0.weight"], fresh["critic.q2.layers.0.weight"])


@needs_two_cpus
def test_the_second_critic_runs_under_the_callers_autograd_modes(second_thread):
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
def test_in_pair_runs_the_second_on_another_thread_and_returns_both_in_order(second_thread,
                                                                            monkeypatch):
    here = threading.get_ident()
    first, second = in_pair(threading.get_ident, threading.get_ident, torch.device("cpu"))
    assert first == here and second != here
    monkeypatch.setattr(paco.pair, "SECOND_THREAD", "off")
    assert in_pair(threading.get_ident, threading.get_ident, torch.device("cpu")) == (here, here)


def test_no_second_thread_where_torch_runs_on_several(second_thread, monkeypatch):
    monkeypatch.setattr(paco.pair, "SECOND_THREAD", "auto")
    monkeypatch.setattr(paco.pair, "_timer", PairTimer())  # its first block goes threaded
    here = threading.get_ident()
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert in_pair(threading.get_ident, threading.get_ident, torch.device("cpu"))[1] != here
        torch.set_num_threads(2)
        assert in_pair(threading.get_ident, threading.get_ident,
                       torch.device("cpu")) == (here, here)
    finally:
        torch.set_num_threads(threads)


def timed_blocks(timer: PairTimer, seconds_per_call: dict[bool, float], blocks: int) -> list:
    """Feed ``blocks`` blocks of calls taking ``seconds_per_call[threaded]`` each; return
    the way each block went."""
    ways = []
    for _ in range(blocks):
        way = timer.threaded()
        ways.append(way)
        for _ in range(BLOCK):
            assert timer.threaded() == way  # a block runs one way throughout
            timer.record(way, seconds_per_call[way])
    return ways


def test_the_timer_keeps_the_faster_way_and_tries_the_other_now_and_then():
    timer = PairTimer()
    ways = timed_blocks(timer, {True: 1.0e-3, False: 1.2e-3}, 2 * TRIAL_EVERY)
    assert ways[:4] == [True, False, True, False]  # both ways timed first
    assert ways[4:] == [w != (i % TRIAL_EVERY == TRIAL_EVERY - 1) for i, w in
                        enumerate([True] * (len(ways) - 4), start=4)]
    # the machine gets busy: the first block threaded is slower than the last trial in turn,
    # so the blocks after it go in turn, with a threaded trial at the end of the period
    slower_now = timed_blocks(timer, {True: 1.3e-3, False: 1.2e-3}, TRIAL_EVERY)
    assert slower_now == [True] + [False] * (TRIAL_EVERY - 2) + [True]


def test_an_error_in_the_second_reaches_the_caller_after_the_first_ran(second_thread):
    ran = []

    def fails():
        raise ValueError("second failed")

    with pytest.raises(ValueError, match="second failed"):
        in_pair(lambda: ran.append("first"), fails, torch.device("cpu"))
    assert ran == ["first"]
