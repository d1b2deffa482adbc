"""Subnormal floats are flushed wherever paco trains or acts (slow arithmetic on x86 CPUs)."""

import copy
import threading

import numpy as np
import pytest
import torch

from paco.agent import MultiTaskSAC
from paco.bench import age_like_training, random_batch, subnormal_count, subnormals_kept
from paco.cli import main
from paco.config import preset
from paco.fastpath import flush_subnormals

SUBNORMAL_BITS = 1 << 20
"""The bits of a float32 of about 1.5e-39, below the smallest normal float (1.2e-38)."""
SMALLEST_NORMAL_BITS = 1 << 23


def smoke_agent() -> MultiTaskSAC:
    torch.manual_seed(0)
    return MultiTaskSAC(preset("smoke").agent, 2, 39, 4)


def subnormal_like(t: torch.Tensor) -> torch.Tensor:
    return torch.full(t.shape, SUBNORMAL_BITS, dtype=torch.int32).view(torch.float32)


def test_aged_agent_holds_subnormals_and_one_update_flushes_them_all():
    agent = smoke_agent()
    batch = random_batch(2, 16)
    age_like_training(agent, batch)
    aged, total = subnormal_count(agent)
    assert aged > 0.02 * total  # the ageing mirrors a trained run (several % of all values)
    kept = copy.deepcopy(agent)  # copies, not arithmetic: the subnormals stay
    assert subnormal_count(kept)[0] == aged
    with subnormals_kept():  # without flushing, an update keeps them (dead units: no gradient)
        kept.update(batch)
    assert subnormal_count(kept)[0] > 0
    agent.update(batch)  # as paco runs: flushed
    assert subnormal_count(agent) == (0, total)


def test_numpy_acting_path_flushes_in_the_training_thread():
    """`NumpyActor` runs in the thread that steps the envs; its NumPy arithmetic flushes."""
    agent = smoke_agent()
    with torch.no_grad():
        for layer in agent.actor.net.layers:
            layer.weight.zero_()
            layer.bias.zero_()
        last = agent.actor.net.layers[-1].bias
        last.copy_(subnormal_like(last))  # a copy, not arithmetic: the bits stay subnormal
    obs = np.ones((2, 39), np.float32)
    mean, _ = agent.numpy_actor.mean_and_log_std(obs)
    assert np.all(mean.view(np.int32) == 0)  # 0 · x + subnormal bias, read as zero
    with subnormals_kept():
        kept, _ = agent.numpy_actor.mean_and_log_std(obs)
    # compared as bits: with flushing on, a comparison reads a subnormal as zero too
    bits = kept.view(np.int32)
    assert np.all((bits > 0) & (bits < SMALLEST_NORMAL_BITS))


def test_an_agent_built_in_another_thread_flushes_there():
    seen = {}

    def work() -> None:
        torch.set_flush_denormal(False)  # a new thread as some hosts start it
        smoke_agent()
        x = torch.full((4,), SUBNORMAL_BITS, dtype=torch.int32).view(torch.float32)
        seen["flushed"] = bool((x * 1.0 == 0).all())

    thread = threading.Thread(target=work)
    thread.start()
    thread.join()
    assert seen["flushed"]
    assert flush_subnormals()  # importing paco came before torch's worker threads


def test_trained_case_on_a_checkpoint_and_refuses_cuda_cleanly(smoke_run, capsys):
    assert main(["bench", "--size", "tiny", "--case", "trained", "--repeats", "1",
                 "--checkpoint", str(smoke_run.run_dir), "--json"]) == 0
    out = capsys.readouterr().out
    assert '"trained_agent"' in out and str(smoke_run.run_dir) in out
    if not torch.cuda.is_available():
        assert main(["bench", "--case", "trained", "--device", "cuda"]) == 2


@pytest.mark.parametrize("flush", [True, False])
def test_subnormals_kept_restores_flushing(flush):
    with subnormals_kept():
        x = torch.full((4,), SUBNORMAL_BITS, dtype=torch.int32).view(torch.float32)
        assert bool((x * 1.0 != 0).all())
    assert bool((x * 1.0 == 0).all())
