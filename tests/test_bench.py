"""`paco bench` and the fast paths it measures: same numbers as the reference forms."""

import contextlib
import json

import numpy as np
import pytest
import torch

from paco import agent as agent_module
from paco.agent import MultiTaskSAC
from paco.bench import per_sample_forward, plain_mlp, random_batch
from paco.buffer import TaskReplayBuffer
from paco.cli import main
from paco.config import VARIANTS, AgentConfig
from paco.fastpath import GraphedUpdate
from paco.nn import CompositionalLinear, CompositionalMLP

T, K = 3, 4


def formula(layer: CompositionalLinear, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Eq. 5 for one task, written out: x @ Σ_k w_k V_k + Σ_k w_k b_k."""
    weight = sum(w[k] * layer.weight[k] for k in range(layer.num_groups))
    bias = sum(w[k] * layer.bias[k] for k in range(layer.num_groups))
    return x @ weight + bias


def distinct_mlp(sizes: list[int], k: int, seed: int = 0) -> CompositionalMLP:
    torch.manual_seed(seed)
    mlp = CompositionalMLP(sizes[0], sizes[1:-1], sizes[-1], k).double()
    with torch.no_grad():  # distinct groups, so that the mixing shows
        for layer in mlp.layers:
            layer.weight.normal_(0, 0.3)
            layer.bias.normal_()
    return mlp


def grads(loss: torch.Tensor, params: list[torch.Tensor]) -> list[torch.Tensor]:
    return list(torch.autograd.grad(loss, params))


def test_one_sample_per_task_path_matches_formula_and_its_gradients():
    layer = distinct_mlp([5, 3], K).layers[0]
    x = torch.randn(T, 1, 5, dtype=torch.double)
    w = torch.randn(T, K, dtype=torch.double, requires_grad=True)
    y = layer(x, w)
    expected = torch.stack([formula(layer, x[t], w[t]) for t in range(T)])
    torch.testing.assert_close(y, expected)
    params = [layer.weight, layer.bias, w]
    for a, b in zip(grads(y.square().sum(), params), grads(expected.square().sum(), params),
                    strict=True):
        torch.testing.assert_close(a, b)
    # one task, no leading dims: x (1, in), w (K,)
    torch.testing.assert_close(layer(x[1], w[1]), formula(layer, x[1], w[1]))


def test_one_sample_path_agrees_with_the_grouped_path():
    mlp = distinct_mlp([6, 8, 8, 2], K)
    x = torch.randn(T, 2, 6, dtype=torch.double)
    w = torch.randn(T, K, dtype=torch.double)
    both = mlp(x, w)  # B = 2: composed weights
    for i in range(2):
        torch.testing.assert_close(mlp(x[:, i:i + 1], w), both[:, i:i + 1])


def test_per_sample_reference_equals_grouped_form_and_gradients():
    mlp = distinct_mlp([7, 9, 9, 3], K)
    per_task = 4
    x = torch.randn(T, per_task, 7, dtype=torch.double)
    w = torch.randn(T, K, dtype=torch.double, requires_grad=True)
    grouped = mlp(x, w)
    task_of_sample = torch.arange(T).repeat_interleave(per_task)
    per_sample = per_sample_forward(mlp, x.reshape(-1, 7), w[task_of_sample])
    torch.testing.assert_close(per_sample.view(T, per_task, 3), grouped)
    params = [*mlp.parameters(), w]
    for a, b in zip(grads(grouped.square().sum(), params),
                    grads(per_sample.square().sum(), params), strict=True):
        torch.testing.assert_close(a, b)


def test_plain_mlp_has_the_same_widths():
    net = plain_mlp([43, 16, 16, 1])
    assert [m.weight.shape for m in net if isinstance(m, torch.nn.Linear)] == [
        (16, 43), (16, 16), (1, 16)]


def make_agent(variant: str, seed: int = 0) -> MultiTaskSAC:
    torch.manual_seed(seed)
    cfg = AgentConfig(**VARIANTS[variant], num_groups=K, hidden=(16, 16), batch_size=T * 8)
    return MultiTaskSAC(cfg, T, obs_dim=39, action_dim=4)


def plain_update_agent(variant: str) -> MultiTaskSAC:
    """The same agent with the unoptimised pieces: for-loop Adam, critic not frozen."""
    agent = make_agent(variant)
    for name, opt in agent.optimizers().items():
        params = opt.param_groups[0]["params"]
        setattr(agent, f"{name}_opt",
                torch.optim.Adam(params, lr=opt.param_groups[0]["lr"], foreach=False))
    return agent


@pytest.mark.parametrize("variant", ["paco", "mtsac"])
def test_optimised_update_equals_the_plain_update(variant, monkeypatch):
    batches = [random_batch(T, 8, seed=s) for s in range(3)]
    fast, plain = make_agent(variant), plain_update_agent(variant)
    assert all(opt.param_groups[0]["fused"] for opt in fast.optimizers().values())
    stats = []
    for agent in (fast, plain):
        if agent is plain:  # the critic's parameters keep requires_grad in the actor loss
            monkeypatch.setattr(agent_module, "_frozen", lambda module: contextlib.nullcontext())
        torch.manual_seed(7)
        stats.append([agent.update(b) for b in batches * 2])
    for a, b in zip(fast.state_dict().values(), plain.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    for sa, sb in zip(*stats, strict=True):
        for key in sa:
            torch.testing.assert_close(sa[key], sb[key], rtol=1e-5, atol=1e-6)


def test_frozen_critic_keeps_its_flags_and_gets_no_actor_gradient():
    agent = make_agent("paco")
    agent.critic.q1.layers[0].weight.requires_grad_(False)  # e.g. a frozen Φ group
    agent.make_optimizers()
    agent.update(random_batch(T, 8))
    flags = [p.requires_grad for p in agent.critic.parameters()]
    assert flags.count(False) == 1 and agent.critic.q1.layers[0].weight.grad is None


def test_act_draws_what_sample_draws():
    agent = make_agent("paco")
    obs = torch.randn(T, 5, 39)
    torch.manual_seed(3)
    expected = agent.actor.sample(obs, agent.composition)[0]
    torch.manual_seed(3)
    torch.testing.assert_close(agent.act(obs), expected)
    torch.testing.assert_close(agent.act(obs, deterministic=True),
                               agent.actor.deterministic(obs, agent.composition))


def test_graphed_update_wrapper_without_capture_equals_update():
    """The --cuda-graph wrapper's copy-in path, run eagerly (no GPU needed)."""
    batches = [random_batch(T, 8, seed=s) for s in range(2)]
    a, b = make_agent("paco"), make_agent("paco")
    graphed = GraphedUpdate(b.update, b.optimizers().values(), batches[0], capture=False)
    for batch in batches:
        torch.manual_seed(1)
        expected = a.update(batch)
        torch.manual_seed(1)
        got = graphed(batch)
        for key in expected:
            torch.testing.assert_close(got[key], expected[key])
    for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
        torch.testing.assert_close(x, y)


def test_tiny_bench_runs_through_the_cli_and_reports_its_fields(capsys):
    assert main(["bench", "--size", "tiny", "--json"]) == 0
    results = json.loads(capsys.readouterr().out)
    assert [r["case"] for r in results] == ["layer", "update", "collect", "train", "trained"]
    sides = {"layer": {"grouped", "plain", "per_sample"}, "update": {"paco", "mtsac"},
             "collect": {"trainer", "trainer_mtsac", "raw"},
             "train": {"trainer_per_vstep", "raw_per_vstep"},
             "trained": {"trained", "fresh", "trained_no_flush", "fresh_no_flush"}}
    for r in results:
        assert r["size"] == "tiny" and r["device"] == "cpu"
        assert set(r["median_ms"]) == sides[r["case"]]
        assert all(v > 0 for v in r["median_ms"].values())
        assert r["ratio"] > 0 and isinstance(r["met"], dict)
        assert {"targets", "threads", "repeats", "load_avg_1min", "ratio_definition"} <= set(r)
    layer, update, collect, train, trained = results
    assert layer["ratio_per_sample"] > 0 and layer["cpu_ratio"] > 0
    assert set(layer["met"]) == {"ratio", "ratio_per_sample"}
    assert update["cpu_ratio"] > 0 and collect["cpu_ratio"] > 0 and collect["ratio_mtsac"] > 0
    assert set(train["share"]) == {"act", "env", "store", "sample", "update", "log", "eval",
                                   "other"}
    assert train["shape"]["tensorboard"] is True and train["share"]["log"] > 0
    assert sum(train["share"].values()) == pytest.approx(1.0)
    assert train["env_steps_per_s"] > 0 and train["projected_full_run_hours"] > 0
    assert trained["ratio_no_flush"] > 0 and trained["subnormal_values"]["trained"] > 0


def test_bench_table_and_bad_flags(capsys):
    assert main(["bench", "--size", "tiny", "--case", "layer", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    assert "grouped" in out and "ratio_per_sample" in out
    assert main(["bench", "--repeats", "0"]) == 2
    assert "--repeats" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main(["bench", "--cuda-graph", "--device", "cpu"]) == 2
        assert "--cuda-graph" in capsys.readouterr().err


def test_buffer_packs_numpy_fields_into_the_same_slots():
    rng = np.random.default_rng(0)
    steps = [{"obs": rng.normal(size=(T, 39)), "action": rng.uniform(-1, 1, (T, 4)).astype(
        np.float32), "reward": rng.normal(size=T), "next_obs": rng.normal(size=(T, 39)),
        "done": rng.random(T) < 0.5} for _ in range(3)]
    packed, per_field = TaskReplayBuffer(T, 4, 39, 4), TaskReplayBuffer(T, 4, 39, 4)
    for step in steps:
        packed.add(**step)
        per_field.add(**{k: torch.as_tensor(v) for k, v in step.items()})
    for k in packed.data:
        assert torch.equal(packed.data[k], per_field.data[k])


def test_acting_path_is_bit_identical_after_appending_a_zero_weight_group():
    """What ``paco extend`` relies on: new groups with w = 0 leave old tasks' actions alone."""
    small = distinct_mlp([6, 8, 2], K).float()
    big = CompositionalMLP(6, [8], 2, K + 1)
    with torch.no_grad():
        for a, b in zip(small.layers, big.layers, strict=True):
            b.weight[:K], b.bias[:K] = a.weight, a.bias
            b.weight[K].normal_()
            b.bias[K].normal_()
    x, w = torch.randn(T, 1, 6), torch.randn(T, K)
    with torch.inference_mode():
        assert torch.equal(small(x, w), big(x, torch.cat([w, torch.zeros(T, 1)], 1)))


def test_train_case_runs_without_the_training_curves(capsys):
    assert main(["bench", "--case", "train", "--size", "tiny", "--json", "--no-tensorboard"]) == 0
    (train,) = json.loads(capsys.readouterr().out)
    assert train["shape"]["tensorboard"] is False and train["share"]["log"] < 0.01
    assert train["env_steps_per_s"] > 0
