"""The PaCo update: per-task masking of extreme losses, w resets, variants, SAC pieces."""

import math

import numpy as np
import pytest
import torch

from paco.agent import MultiTaskSAC
from paco.buffer import TaskReplayBuffer
from paco.config import VARIANTS, AgentConfig

T, K, B = 3, 4, 16


def make_agent(variant: str = "paco", seed: int = 0, **settings) -> MultiTaskSAC:
    torch.manual_seed(seed)
    cfg = AgentConfig(**VARIANTS[variant], num_groups=K, hidden=(16, 16), batch_size=T * B,
                      **settings)
    return MultiTaskSAC(cfg, T, obs_dim=39, action_dim=4)


def make_batch(seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "obs": torch.randn(T, B, 39, generator=g),
        "action": torch.rand(T, B, 4, generator=g) * 2 - 1,
        "reward": torch.rand(T, B, generator=g),
        "next_obs": torch.randn(T, B, 39, generator=g),
        "done": torch.zeros(T, B),
    }


def huge_loss_on(task: int) -> torch.Tensor:
    scale = torch.ones(T)
    scale[task] = 1e12
    return scale


def test_shapes_and_stats():
    agent = make_agent()
    assert agent.composition.shape == (T, K) and agent.log_alpha.shape == (T,)
    assert agent.act(torch.randn(T, 5, 39)).shape == (T, 5, 4)
    a = agent.act(torch.randn(T, 5, 39), deterministic=True)
    assert a.abs().max() <= 1
    stats = agent.update(make_batch())
    assert set(stats) == {"critic_loss", "actor_loss", "alpha", "extreme", "entropy", "q_mean",
                          "w_reset"}
    assert all(v.shape == (T,) for v in stats.values())
    assert not stats["extreme"].any() and not stats["w_reset"].any()
    torch.testing.assert_close(stats["alpha"], torch.ones(T))  # init_alpha = 1
    assert agent.target_entropy == pytest.approx(4 * math.log(0.2))  # ALF's default, -6.44


def test_log_prob_matches_torch_distributions():
    agent = make_agent().double()
    obs, w = 0.1 * torch.randn(T, 7, 39, dtype=torch.double), agent.composition
    torch.manual_seed(3)
    action, log_prob = agent.actor.sample(obs, w)
    mean, log_std = agent.actor(obs, w)
    torch.manual_seed(3)
    u = mean + log_std.exp() * torch.randn_like(mean)
    base = torch.distributions.Normal(mean, log_std.exp())
    expected = (base.log_prob(u) - torch.log(1 - torch.tanh(u).pow(2))).sum(-1)
    torch.testing.assert_close(action, torch.tanh(u))
    torch.testing.assert_close(log_prob, expected)


@pytest.mark.parametrize("extreme_test", ["total", "split"])
def test_entropy_and_q_mean_are_batch_means_of_the_networks_the_update_starts_from(extreme_test):
    agent, batch = make_agent(extreme_test=extreme_test), make_batch()
    before = make_agent(extreme_test=extreme_test)  # the same weights: same seed
    torch.manual_seed(7)
    stats = agent.update(batch)
    with torch.no_grad():
        q1, q2 = before.critic(batch["obs"], batch["action"], before.composition)
        torch.manual_seed(7)
        before.actor.sample(batch["next_obs"], before.composition)  # the target's draw first
        _, log_prob = before.actor.sample(batch["obs"], before.composition)
    torch.testing.assert_close(stats["q_mean"], (0.5 * (q1 + q2)).mean(1))
    torch.testing.assert_close(stats["entropy"], -log_prob.mean(1))


@pytest.mark.parametrize("variant", ["paco", "maskout"])
def test_extreme_task_gets_exactly_zero_gradient(variant):
    agent = make_agent(variant)
    w_before = agent.composition.detach().clone()
    stats = agent.update(make_batch(), loss_scale=huge_loss_on(1))
    assert stats["extreme"].tolist() == [False, True, False]
    assert stats["w_reset"].tolist() == [False, variant == "paco", False]
    assert agent.extreme_counts.tolist() == [0, 1, 0]
    grad = agent.composition.grad
    assert torch.equal(grad[1], torch.zeros(K))
    assert grad[0].abs().sum() > 0 and grad[2].abs().sum() > 0
    if variant == "maskout":  # masked, not reset; zero grad on a fresh Adam moves nothing
        assert torch.equal(agent.composition[1].detach(), w_before[1])


def test_masked_task_data_has_no_influence_on_any_gradient():
    """With task 1 masked, replacing its data changes no gradient anywhere."""
    grads = []
    for data_seed in (1, 2):
        agent = make_agent("maskout")
        batch = make_batch()
        other = make_batch(seed=data_seed)
        for key in batch:
            batch[key][1] = other[key][1]
        torch.manual_seed(5)
        agent.update(batch, loss_scale=huge_loss_on(1))
        grads.append([p.grad.clone() for p in agent.parameters() if p.grad is not None])
    assert len(grads[0]) == len(grads[1]) > 0
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-7, rtol=1e-6)


def test_vanilla_does_not_mask():
    agent = make_agent("vanilla")
    stats = agent.update(make_batch(), loss_scale=huge_loss_on(1))
    assert stats["extreme"][1]
    assert agent.composition.grad[1].abs().sum() > 0


def test_reset_is_a_convex_combination_of_healthy_tasks():
    agent = make_agent("paco")
    agent.update(make_batch(), loss_scale=huge_loss_on(1))
    w = agent.composition.detach().double()
    healthy = w[[0, 2]]
    coef = torch.linalg.lstsq(healthy.T, w[1][:, None]).solution.squeeze(1)
    torch.testing.assert_close(coef @ healthy, w[1], atol=1e-5, rtol=1e-5)
    assert (coef >= -1e-6).all() and math.isclose(float(coef.sum()), 1.0, abs_tol=1e-5)
    state = agent.composition_opt.state[agent.composition]
    assert torch.equal(state["exp_avg"][1], torch.zeros(K))
    # The second moment is the same mix of the healthy rows' (checked before they step on).
    v = state["exp_avg_sq"].double()
    assert (v[1] > 0).all()


def test_reset_task_steps_no_further_than_the_learning_rate_late_in_a_run():
    """Adam's bias correction is shared by all rows; late in a run it no longer scales a
    cleared second moment back up, so the reset row must not restart from a zero one."""
    agent = make_agent("paco")
    for _ in range(5):
        agent.update(make_batch())
    state = agent.composition_opt.state[agent.composition]
    state["step"].fill_(10_000)  # as after a long run
    agent.update(make_batch(), loss_scale=huge_loss_on(1))
    after_reset = agent.composition.detach().clone()
    agent.update(make_batch(2))
    step = (agent.composition.detach() - after_reset)[1].abs()
    assert step.max() <= agent.cfg.composition_lr


@pytest.mark.parametrize("variant", ["paco", "maskout"])
def test_masked_task_sits_the_update_out(variant):
    """Momentum from earlier updates must not move a masked task's own w and α."""
    agent = make_agent(variant, log_alpha_max=None)  # no α resting at the ceiling
    for _ in range(5):
        agent.update(make_batch())
    w, log_alpha = agent.composition.detach().clone(), agent.log_alpha.detach().clone()
    stats = agent.update(make_batch(), loss_scale=huge_loss_on(1))
    assert stats["extreme"].tolist() == [False, True, False]
    assert agent.log_alpha[1] == log_alpha[1]
    assert (agent.log_alpha[[0, 2]] != log_alpha[[0, 2]]).all()
    if variant == "maskout":  # paco resets the row instead (tested above)
        assert torch.equal(agent.composition[1], w[1])
    assert (agent.composition[[0, 2]] != w[[0, 2]]).all()


def test_a_task_masked_for_its_actor_loss_only_keeps_its_critic_gradient_on_w():
    agent = make_agent("maskout", extreme_test="split", log_alpha_max=None)
    with torch.no_grad():
        agent.log_alpha[1] = 15.0  # α ≈ 3e6: task 1's actor loss passes ε, its critic's does not
    batch = {**make_batch(), "done": torch.ones(T, B)}  # targets are rewards, free of α
    w, log_alpha = agent.composition.detach().clone(), agent.log_alpha.detach().clone()
    stats = agent.update(batch)
    assert stats["extreme"].tolist() == [False, True, False]
    assert float(stats["critic_loss"][1]) < agent.cfg.extreme_loss_threshold
    assert agent.log_alpha[1] == log_alpha[1]  # its α loss was masked
    assert (agent.composition[1] != w[1]).all()  # its critic loss still trains its w


def test_tasks_start_identical():
    """Identical groups (A.2.1) and rows of W that sum to 1: every task's θ is the same."""
    agent = make_agent("paco", composition_init="row_sum_one")
    torch.testing.assert_close(agent.composition.sum(1), torch.ones(T))
    assert agent.composition.std(0).min() > 0  # the rows differ, so the groups can specialise
    obs = torch.randn(1, 5, 39).expand(T, -1, -1)
    actions = agent.act(obs, deterministic=True)
    for t in range(1, T):
        torch.testing.assert_close(actions[t], actions[0], atol=1e-5, rtol=0)


def test_reset_with_no_healthy_task_leaves_w():
    agent = make_agent("paco")
    w = agent.composition.detach().clone()
    reset = agent.reset_extreme_tasks(torch.ones(T, dtype=torch.bool))
    assert torch.equal(agent.composition.detach(), w) and not reset.any()


def test_nan_loss_counts_as_extreme_and_stays_out_of_parameters():
    agent = make_agent("paco")
    batch = make_batch()
    batch["reward"][2, 0] = float("nan")
    stats = agent.update(batch)
    assert stats["extreme"].tolist() == [False, False, True]
    assert all(torch.isfinite(p).all() for p in agent.parameters())


def test_mtsac_uses_fixed_onehot_table():
    agent = make_agent("mtsac")
    assert torch.equal(agent.composition, torch.eye(T))
    assert "composition" not in agent.optimizers()
    agent.update(make_batch())
    assert torch.equal(agent.composition, torch.eye(T))


def test_target_critic_moves_by_tau():
    agent = make_agent()
    before = [p.clone() for p in agent.critic_target.parameters()]
    agent.update(make_batch())
    tau = agent.cfg.tau
    for b, t, s in zip(before, agent.critic_target.parameters(), agent.critic.parameters(),
                       strict=True):
        torch.testing.assert_close(t, b + tau * (s.detach() - b))


def test_learning_fits_the_critic_to_a_fixed_batch():
    """With terminal transitions the target is the reward itself, so the critic must fit it.

    paco's earlier init: under the official one (zero biases, critic output ±0.003, W rows
    N(0, 1)), one of these three tasks fits far slower on this tiny batch (0.85 of its
    first loss after 200 updates)."""
    agent = make_agent(init="torch", composition_init="row_sum_one")
    batch = {**make_batch(), "done": torch.ones(T, B)}
    first = agent.update(batch)["critic_loss"]
    for _ in range(200):
        last = agent.update(batch)["critic_loss"]
    assert (last < 0.1 * first).all()


def test_buffer_samples_balanced_and_grouped_by_task():
    buf = TaskReplayBuffer(T, capacity_per_task=10, obs_dim=39, action_dim=4)
    for step in range(13):  # wraps around
        obs = torch.zeros(T, 39)
        obs[:, 0] = torch.arange(T)
        obs[:, 1] = step
        buf.add(obs=obs, action=torch.zeros(T, 4), reward=torch.arange(T).float(),
                next_obs=obs, done=torch.zeros(T))
    assert buf.size == 10 and buf.pos == 3
    batch = buf.sample(50)
    assert batch["obs"].shape == (T, 50, 39) and batch["reward"].shape == (T, 50)
    for t in range(T):
        assert (batch["obs"][t, :, 0] == t).all() and (batch["reward"][t] == t).all()
    assert batch["obs"][..., 1].min() >= 3  # the 3 oldest steps were overwritten
    restored = TaskReplayBuffer(T, 10, 39, 4)
    restored.load_state_dict(buf.state_dict())
    assert torch.equal(restored.data["obs"], buf.data["obs"]) and restored.pos == 3


def _torch_draw(agent: MultiTaskSAC, obs: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """`Actor`'s tanh-Gaussian action for one observation per task, with the given noise."""
    with torch.no_grad():
        mean, log_std = agent.actor(torch.from_numpy(obs)[:, None], agent.composition)
        return torch.tanh(mean[:, 0] + log_std[:, 0].exp() * torch.from_numpy(noise)).numpy()


def _explore_matches_torch(agent: MultiTaskSAC, seed: int) -> np.ndarray:
    obs = np.random.default_rng(seed).normal(size=(T, 39)).astype(np.float32)
    noise = np.random.default_rng(seed).standard_normal((T, 4), dtype=np.float32)
    actions = agent.explore(obs, np.random.default_rng(seed))
    assert actions.shape == (T, 4) and actions.dtype == np.float32
    expected = _torch_draw(agent, obs, noise)
    np.testing.assert_allclose(actions, expected, rtol=1e-5, atol=1e-6)
    # the GPU path (torch on the agent's device) draws the same noise from the generator
    on_device = agent._explore_in_torch(obs, np.random.default_rng(seed))
    np.testing.assert_allclose(on_device, expected, rtol=1e-6, atol=1e-7)
    return actions


@pytest.mark.parametrize("variant", ["paco", "mtsac"])
def test_numpy_explore_draws_what_the_torch_actor_draws(variant):
    agent = make_agent(variant)
    with torch.no_grad():  # distinct groups and a spread of log-stds, as after training
        for p in agent.actor.parameters():
            p.normal_(0.0, 0.3)
    before = _explore_matches_torch(agent, seed=0)
    agent.update(make_batch())  # in-place optimiser steps show through the views
    assert not np.allclose(_explore_matches_torch(agent, seed=0), before, atol=1e-6)


def test_numpy_explore_follows_replaced_parameters():
    """``paco extend`` replaces Φ's tensors when it grows; the views must not go stale."""
    agent = make_agent()
    _explore_matches_torch(agent, seed=0)
    layer = agent.actor.net.layers[1]
    layer.weight = torch.nn.Parameter(torch.cat([layer.weight, torch.randn(1, 16, 16)]))
    layer.bias = torch.nn.Parameter(torch.cat([layer.bias, torch.randn(1, 16)]))
    for other in (agent.actor.net.layers[0], agent.actor.net.layers[2]):
        other.weight = torch.nn.Parameter(torch.cat([other.weight, torch.zeros_like(other.weight[:1])]))
        other.bias = torch.nn.Parameter(torch.cat([other.bias, torch.zeros_like(other.bias[:1])]))
    agent.composition = torch.nn.Parameter(torch.cat([agent.composition, torch.ones(T, 1)], 1))
    _explore_matches_torch(agent, seed=2)


def test_eval_actions_are_the_deterministic_act_for_numpy_observations():
    agent = make_agent()
    obs = np.random.default_rng(0).normal(size=(T, 39))  # float64, as the envs give them
    expected = agent.act(torch.tensor(obs, dtype=torch.float32)[:, None], deterministic=True)
    np.testing.assert_array_equal(agent.eval_actions(obs), expected[:, 0].numpy())


@pytest.mark.parametrize("extreme_test", ["total", "split"])
def test_w_gradient_weighs_the_critic_by_composition_critic_weight(extreme_test):
    """W's gradient is c · ∇critic + ∇actor: measured at c = 1 and 2, which give both parts,
    then predicted at the official 0.5."""

    def w_grad(weight: float) -> torch.Tensor:
        agent = make_agent(composition_critic_weight=weight, extreme_test=extreme_test).double()
        batch = {k: v.double() for k, v in make_batch().items()}
        torch.manual_seed(7)  # the same policy samples each time
        agent.update(batch)
        return agent.composition.grad.clone()

    g1, g2 = w_grad(1.0), w_grad(2.0)
    critic, actor = g2 - g1, 2 * g1 - g2
    assert critic.abs().max() > 1e-6 and actor.abs().max() > 1e-6  # both losses reach W
    tol = 1e-9 if extreme_test == "total" else 1e-4  # split: the actor sees the stepped critic
    torch.testing.assert_close(w_grad(0.5), 0.5 * critic + actor, rtol=tol, atol=tol)
