"""The settings where paco follows the official PaCo code, the small CPU presets' own values,
and old configs' migrations (`paco.migrate`).

Every key gets a short real check of what it controls; the presets are read; a run folder
whose config lacks these keys (tests/data/legacy-smoke, format 1) still loads, evaluates and
resumes as the run it was.
"""

import copy
import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import paco
import paco.config as config_module
from continual.sac import task_view
from continual.stage import assemble
from paco.agent import CRITIC_OUTPUT_BOUND, PROJECTION_GAIN, TRUNCATED_NORMAL_STD, MultiTaskSAC
from paco.bench import random_batch
from paco.checkpoint import agent_from_checkpoint, read_checkpoint, run_checkpoints
from paco.cli import main as cli_main
from paco.config import (
    CPU_AGENT,
    PRESETS,
    AgentConfig,
    LogConfig,
    TrainConfig,
    apply_overrides,
    flatten,
    from_dict,
    parse_set,
    preset,
    to_dict,
    validate,
)
from paco.envs import ACTION_DIM, OBS_DIM
from paco.errors import PacoError
from paco.fastpath import one_blas_thread
from paco.migrate import CONFIG_FORMAT, FORMAT_1_MISSING, migrate
from paco.nn import CLIPPED_LOG_STD_MAX, CLIPPED_LOG_STD_MIN, NETWORKS
from paco.run_folder import read_run_config
from paco.train import train

OFFICIAL = {
    "buffer_per_task": 1_000_000,  # replay_buffer_length=1000000 per env, 10 envs, 10 tasks
    "warmup_actions": "policy",  # initial_collect_steps, collected by rollout_step
    "agent.alpha_lr": 1e-4,  # alpha_lr = 1e-4
    "agent.log_alpha_min": -10.0,  # min_log_alpha=-10.0
    "agent.log_alpha_max": 0.0,  # max_log_alpha=0.0
    "agent.target_entropy": "auto",  # calc_default_target_entropy, min_prob=0.1
    "agent.extreme_test": "total",  # _convert_loss_into_task_loss
    "agent.std_transform": "clipped_exp",  # clipped_exp(clip_value_min=-10, clip_value_max=2)
    "agent.init": "official",
    "agent.composition_init": "normal",  # TaskEncodingNetwork, last_kernel_initializer=None
    "agent.composition_critic_weight": 0.5,  # TD loss zero-padded on step 2 of 2, then averaged
}
"""The official code's value of every key where the small CPU presets differ (paco/examples/
metaworld_mt10_paco_conf.py and the PaCo_ALF fork of ALF)."""
LEGACY_RUN = Path(__file__).parent / "data" / "legacy-smoke"
"""A smoke run whose config.json and checkpoint lack the `OFFICIAL` keys (tests/data/README.md)."""
CPU_VALUES = {"buffer_per_task": 0, "warmup_actions": "uniform"} | {
    f"agent.{k}": v for k, v in CPU_AGENT.items()}
"""The quick and smoke presets' values of the `OFFICIAL` keys."""
T = 3


def agent_with(seed: int = 0, tasks: int = T, **settings) -> MultiTaskSAC:
    """A small agent of the default (official) settings but ``settings``, seeded."""
    torch.manual_seed(seed)
    cfg = replace(AgentConfig(num_groups=4, hidden=(32, 32), batch_size=tasks * 16), **settings)
    return MultiTaskSAC(cfg, tasks, OBS_DIM, ACTION_DIM)


def flat(config: TrainConfig) -> dict:
    """A config's values by dotted key."""
    return flatten(to_dict(config))


# ----------------------------------------------------------------------------- presets

def test_every_key_has_an_official_and_a_cpu_preset_value():
    assert set(OFFICIAL) == set(CPU_VALUES) == set(FORMAT_1_MISSING)
    assert config_module.OFFICIAL == OFFICIAL


def test_paper_preset_and_the_defaults_are_the_official_set_up():
    for config in (PRESETS["paper"], TrainConfig()):
        values = flat(config)
        assert {k: values[k] for k in OFFICIAL} == OFFICIAL
    assert PRESETS["paper"] == TrainConfig()


def test_quick_and_smoke_use_the_cpu_settings_and_quick_official_does_not():
    for name in ("quick", "smoke"):
        values = flat(preset(name))
        assert {k: values[k] for k in CPU_VALUES} == CPU_VALUES
    quick, official = flat(preset("quick")), flat(preset("quick-official"))
    assert {k: official[k] for k in OFFICIAL} == OFFICIAL
    assert {k: v for k, v in official.items() if k not in OFFICIAL} == \
        {k: v for k, v in quick.items() if k not in OFFICIAL}


def test_new_keys_parse_from_the_command_line():
    cfg = apply_overrides(TrainConfig(), parse_set([
        "agent.target_entropy=-4", "agent.log_alpha_min=none", "agent.log_alpha_max=inf",
        "agent.std_transform=tanh", "buffer_per_task=2e3", "warmup_actions=uniform"]))
    a = cfg.agent
    assert a.target_entropy == -4.0 and a.log_alpha_min is None and a.log_alpha_max == math.inf
    assert a.std_transform == "tanh" and cfg.buffer_per_task == 2000
    assert cfg.warmup_actions == "uniform"
    auto = apply_overrides(cfg, parse_set(["agent.target_entropy=auto"]))
    assert auto.agent.target_entropy == "auto"
    for bad in ("agent.target_entropy=high", "agent.init=xavier", "agent.extreme_test=sum",
                "warmup_actions=random", "agent.composition_init=ones",
                "agent.log_alpha_min=1", "buffer_per_task=-1"):
        with pytest.raises(PacoError):
            validate(apply_overrides(TrainConfig(), parse_set([bad])))


def test_help_lists_and_documents_every_new_key(capsys):
    with pytest.raises(SystemExit):
        cli_main(["train", "--help"])
    out = capsys.readouterr().out
    for key in OFFICIAL:
        assert key in out
    assert "quick-official" in out and "row_sum_one" in out and "clipped_exp" in out


# ----------------------------------------------------------------------------- old runs

def old_config_dict() -> dict:
    """`to_dict` of a format-1 config without the `OFFICIAL` keys, α lr 3e-4."""
    data = to_dict(TrainConfig())
    del data["format"]
    for key in OFFICIAL:
        section, _, name = key.rpartition(".")
        (data[section] if section else data).pop(name)
    data["agent"]["alpha_lr"] = 3e-4
    return data


def test_an_old_config_dict_means_the_old_behaviour():
    config = from_dict(old_config_dict())
    values = flat(config)
    assert {k: values[k] for k in FORMAT_1_MISSING} == FORMAT_1_MISSING
    agent = MultiTaskSAC(replace(config.agent, hidden=(8,)), 10, OBS_DIM, ACTION_DIM)
    assert agent.target_entropy == -4.0 and agent.actor.std_transform == "tanh"
    torch.testing.assert_close(agent.composition.detach().sum(1), torch.ones(10))


def test_configs_carry_their_format_and_each_format_migrates():
    data = to_dict(preset("smoke"))
    assert data["format"] == CONFIG_FORMAT == 2
    assert "format" not in to_dict(preset("smoke").agent)  # only a whole run's config has one
    # format 2 keeps every value it holds; format 1 fills the keys it lacks, and only those
    current = flatten(data)
    assert migrate(current) == {k: v for k, v in current.items() if k != "format"}
    lacking = {k: v for k, v in current.items() if k not in ("format", "agent.init")}
    assert migrate(lacking) == lacking | {"agent.init": "torch"}
    assert from_dict(old_config_dict()) != from_dict(to_dict(TrainConfig()))
    assert from_dict(to_dict(TrainConfig())) == TrainConfig()
    for bad in (3, "2", 0):
        with pytest.raises(PacoError, match=f"format {bad!r}.*reads formats 1 to 2"):
            from_dict(data | {"format": bad})


def test_a_new_config_dict_round_trips():
    config = apply_overrides(TrainConfig(), parse_set(["agent.log_alpha_min=none"]))
    assert from_dict(json.loads(json.dumps(to_dict(config)))) == config


@pytest.fixture
def legacy_run(tmp_path):
    run = tmp_path / "legacy-smoke"
    shutil.copytree(LEGACY_RUN, run)
    return run


def test_a_run_from_before_the_keys_loads_evaluates_and_resumes(legacy_run, capsys):
    saved = json.loads((legacy_run / "config.json").read_text())["config"]
    assert "std_transform" not in saved["agent"] and "buffer_per_task" not in saved
    assert "log" not in saved  # it has no training-curve settings either
    config = read_run_config(legacy_run)
    assert {k: flat(config)[k] for k in FORMAT_1_MISSING} == FORMAT_1_MISSING
    assert config.log == LogConfig()
    policy = paco.load(legacy_run)
    assert policy.agent.actor.std_transform == "tanh" and policy.agent.target_entropy == -4.0
    obs = np.zeros((2, OBS_DIM), np.float32)
    assert policy.act(obs, 0).shape == (2, ACTION_DIM)
    assert cli_main(["eval", "--checkpoint", str(legacy_run), "--episodes", "1", "--json"]) == 0
    assert set(json.loads(capsys.readouterr().out)["success"]) == {"reach-v3", "push-v3"}

    done = config.total_steps
    result = train(replace(config, total_steps=done + 20), legacy_run, resume=True,
                   progress=False)
    assert result.env_steps == done + 20 and result.agent.cfg == config.agent
    ckpt = read_checkpoint(run_checkpoints(legacy_run)[-1])
    assert ckpt["env_steps"] == done + 20 and ckpt["updates"] > 0
    assert from_dict(ckpt["config"]) == replace(config, total_steps=done + 20)
    assert "std_transform" in ckpt["config"]["agent"]  # written back out in full


# ----------------------------------------------------------------------------- the actor's std

def raw_log_std(agent: MultiTaskSAC, obs: torch.Tensor) -> torch.Tensor:
    return agent.actor.net(obs, agent.composition)[..., ACTION_DIM:]


@pytest.mark.parametrize("transform", ["clipped_exp", "tanh"])
def test_std_transform_maps_the_raw_output(transform):
    agent = agent_with(std_transform=transform)
    obs = 3 * torch.randn(T, 64, OBS_DIM)
    with torch.no_grad():
        agent.actor.net.layers[-1].weight[..., ACTION_DIM:] *= 1000  # past the clamp bounds
        raw = raw_log_std(agent, obs)
        _, log_std = agent.actor(obs, agent.composition)
    if transform == "clipped_exp":
        assert (raw < CLIPPED_LOG_STD_MIN).any() and (raw > CLIPPED_LOG_STD_MAX).any()
        expected = raw.clamp(CLIPPED_LOG_STD_MIN, CLIPPED_LOG_STD_MAX)
    else:
        expected = -5 + 3.5 * (torch.tanh(raw) + 1)
    torch.testing.assert_close(log_std, expected)


def test_initial_std_is_one_under_the_official_code_and_0_22_before():
    """With zero biases (official init) a zero observation gives raw = 0 exactly: std =
    exp(0) = 1 under clipped_exp, exp(-5 + 3.5) = 0.223 under tanh. On a real-sized actor and
    spread-out observations the official start stays near 1: its output layer's gain is 0.3."""
    zero = torch.zeros(T, 1, OBS_DIM)
    for transform, std in (("clipped_exp", 1.0), ("tanh", math.exp(-1.5))):
        agent = agent_with(std_transform=transform)
        with torch.no_grad():
            log_std = agent.actor(zero, agent.composition)[1]
        torch.testing.assert_close(log_std.exp(), torch.full_like(log_std, std))
    agent = agent_with(hidden=(400, 400, 400), num_groups=5, tasks=10)
    with torch.no_grad():
        log_std = agent.actor(torch.randn(10, 256, OBS_DIM), agent.composition)[1]
    assert 0.8 < float(log_std.exp().median()) < 1.25


@pytest.mark.parametrize("transform", ["clipped_exp", "tanh"])
def test_numpy_acting_path_equals_the_torch_path(transform):
    agent = agent_with(std_transform=transform)
    obs = np.random.default_rng(0).normal(size=(T, OBS_DIM)).astype(np.float32)
    numpy_actions = agent.explore(obs, np.random.default_rng(5))
    torch_actions = agent._explore_in_torch(obs, np.random.default_rng(5))
    np.testing.assert_allclose(numpy_actions, torch_actions, rtol=1e-5, atol=1e-6)
    mean, log_std = agent.numpy_actor.mean_and_log_std(obs)
    with torch.no_grad():
        t_mean, t_log_std = agent.actor(torch.from_numpy(obs)[:, None], agent.composition)
    np.testing.assert_allclose(log_std, t_log_std[:, 0].numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(mean, t_mean[:, 0].numpy(), rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------------- temperature

def test_target_entropy_auto_is_alfs_default_for_meta_world():
    auto = agent_with().target_entropy
    assert auto == pytest.approx(4 * (math.log(1 - -1) + math.log(0.1)))
    assert auto == pytest.approx(-6.4378, abs=1e-4)
    assert agent_with(target_entropy=-4.0).target_entropy == -4.0


def test_log_alpha_floor_and_ceiling_hold_after_updates_that_push_past_them():
    batch = random_batch(T, 16)
    # An entropy above the target drives log α down: the parameter passes the floor, the
    # α that the update uses stays at it (as the official clamp_min does).
    down = agent_with(alpha_lr=5.0, target_entropy=-1e3)
    for _ in range(4):
        stats = down.update(batch)
    assert (down.log_alpha < -10).all()
    torch.testing.assert_close(stats["alpha"], torch.full((T,), math.exp(-10.0)))
    # A target above the entropy drives it up: clamped to the ceiling in place.
    up = agent_with(alpha_lr=5.0, target_entropy=1e3)
    for _ in range(4):
        up.update(batch)
    assert torch.equal(up.log_alpha.detach(), torch.zeros(T))
    free = agent_with(alpha_lr=5.0, target_entropy=1e3, log_alpha_min=None, log_alpha_max=None)
    free.update(batch)
    assert (free.log_alpha > 1).all()


def test_alpha_lr_is_the_temperature_optimisers_rate():
    assert agent_with().alpha_opt.param_groups[0]["lr"] == 1e-4
    assert agent_with(alpha_lr=3e-4).alpha_opt.param_groups[0]["lr"] == 3e-4


# ----------------------------------------------------------------------------- initialisation

def test_composition_init_normal_and_row_sum_one():
    normal = agent_with(seed=4, tasks=250, composition_init="normal").composition.detach()
    assert abs(float(normal.mean())) < 0.1 and 0.9 < float(normal.std()) < 1.1
    assert (normal.sum(1) - 1).abs().max() > 0.5
    centred = agent_with(seed=4, tasks=250, composition_init="row_sum_one").composition.detach()
    torch.testing.assert_close(centred.sum(1), torch.ones(250))
    torch.testing.assert_close(centred, normal - normal.mean(1, keepdim=True) + 1 / 4)


def test_official_init_draws_what_the_official_code_draws():
    agent = agent_with(hidden=(256, 256))
    actor = NETWORKS["compositional"].layers(agent.actor.net)
    critics = [NETWORKS["compositional"].layers(q) for q in (agent.critic.q1, agent.critic.q2)]
    for layer in actor + critics[0] + critics[1]:
        assert torch.equal(layer.bias, torch.zeros_like(layer.bias))
        for k in range(1, layer.num_groups):  # identical groups, A.2.1
            assert torch.equal(layer.weight[k], layer.weight[0])

    def within(layer, bound):
        top = float(layer.weight.detach().abs().max())
        return 0.9 * bound < top <= bound

    for layer in actor[:-1]:  # Xavier-uniform
        assert within(layer, math.sqrt(6 / (layer.in_features + layer.out_features)))
    for layers in critics:
        for layer in layers[:-1]:  # variance scaling, gain √(1/3), uniform: U(±1/√fan_in)
            assert within(layer, 1 / math.sqrt(layer.in_features))
        assert layers[-1].weight.abs().max() <= CRITIC_OUTPUT_BOUND
    out = actor[-1].weight.detach()[0]  # the mean and std projections: gain 0.3, truncated normal
    std = PROJECTION_GAIN / math.sqrt(actor[-1].in_features)
    assert out.abs().max() <= 2 * std / TRUNCATED_NORMAL_STD
    assert 0.9 * std < float(out.std()) < 1.1 * std


def test_torch_init_is_nn_linears_default():
    agent = agent_with(init="torch")
    layers = NETWORKS["compositional"].layers
    for layer in layers(agent.actor.net) + layers(agent.critic.q1):
        bound = 1 / math.sqrt(layer.in_features)
        assert (layer.bias != 0).all() and layer.bias.abs().max() <= bound
        assert layer.weight.abs().max() <= bound
        assert torch.equal(layer.weight[1], layer.weight[0])


# ----------------------------------------------------------------------------- extreme test

def total_only_batch() -> tuple[dict[str, torch.Tensor], float]:
    """A batch on which task 1's total loss passes ε while its critic and actor losses do
    not, and an ε for it.

    With log α = 1 and target entropy -1e5, every task's α term is about 1e5 (the actor
    terms are tens); with done = 1 and Q about 0 at the start, a task's critic loss is
    about 2 r². Task 1 gets r = 55: critic about 6e3, which adds half of it, 3e3, to its
    total. ε = 1.01e5 sits between the others' totals and task 1's.
    """
    batch = random_batch(T, 16)
    batch["done"] = torch.ones(T, 16)
    batch["reward"] = torch.zeros(T, 16)
    batch["reward"][1] = 55.0
    return batch, 1.01e5


def test_total_test_masks_a_task_whose_sum_passes_when_no_part_does():
    batch, eps = total_only_batch()
    settings = dict(extreme_loss="mask", init_alpha=math.e, target_entropy=-1e5,
                    extreme_loss_threshold=eps, log_alpha_max=None)
    split = agent_with(extreme_test="split", **settings)
    total = agent_with(extreme_test="total", **settings)
    torch.manual_seed(3)
    split_stats = split.update(batch)
    torch.manual_seed(3)
    total_stats = total.update(batch)
    assert not split_stats["extreme"].any()  # neither part alone passes ε ...
    assert 5e3 < float(split_stats["critic_loss"][1]) < eps
    assert (split_stats["actor_loss"].abs() < eps).all()
    assert total_stats["extreme"].tolist() == [False, True, False]  # ... their sum does
    for grad in (total.composition.grad, total.log_alpha.grad):  # every term is masked
        assert torch.equal(grad[1], torch.zeros_like(grad[1])) and (grad[[0, 2]] != 0).any()
    torch.testing.assert_close(total_stats["critic_loss"], split_stats["critic_loss"])


def test_total_test_gives_the_gradients_of_the_split_losses():
    """The official actor loss, 0.5 |(dQ/da + a).detach() - a|² (ALF's form), has the
    gradient of -Q. The split update steps the critic before its actor loss; with the critic's
    learning rate at 0 both updates see one critic, and every gradient matches."""
    batch = random_batch(T, 16)
    split, total = agent_with(extreme_test="split"), agent_with(extreme_test="total")
    split.critic_opt.param_groups[0]["lr"] = 0.0
    for agent in (split, total):
        torch.manual_seed(3)
        agent.update(batch)
    for a, b in zip(split.parameters(), total.parameters(), strict=True):
        assert (a.grad is None) == (b.grad is None)
        if a.grad is not None:
            torch.testing.assert_close(a.grad, b.grad, rtol=1e-4, atol=1e-7)


# ----------------------------------------------------------------------------- runs

@pytest.fixture(scope="module")
def warmup_run(tmp_path_factory):
    """A smoke run with every official setting, 30 vector steps of policy warm-up and a
    20-transition buffer per task, saved in its checkpoint."""
    config = apply_overrides(preset("smoke"), OFFICIAL | {
        "buffer_per_task": 20, "exploration_steps": 50, "total_steps": 60, "eval_every": 60,
        "save_buffer": True})
    run = tmp_path_factory.mktemp("runs") / "warmup"
    train(config, run, progress=False)
    return config, read_checkpoint(run_checkpoints(run)[-1])


def test_buffer_holds_buffer_per_task_transitions_per_task(warmup_run):
    _, ckpt = warmup_run
    buffer = ckpt["buffer"]
    assert buffer["capacity"] == 20 and buffer["size"] == 20 and buffer["pos"] == 30 % 20
    assert buffer["data"]["obs"].shape == (2, 20, OBS_DIM)


def test_warmup_actions_are_the_untrained_policys_draws(warmup_run):
    """Replaying the run's NumPy stream through the saved (never updated) agent gives
    exactly the stored actions: uniform actions could not match."""
    config, ckpt = warmup_run
    assert ckpt["updates"] == 0
    agent = agent_from_checkpoint(ckpt)
    data, pos = ckpt["buffer"]["data"], ckpt["buffer"]["pos"]
    rng = np.random.default_rng(config.seed)
    for _ in range(30 - 20):  # the overwritten steps
        rng.standard_normal((2, ACTION_DIM), dtype=np.float32)
    with one_blas_thread():  # as the training loop acts
        for i in np.roll(np.arange(20), -pos):  # oldest first
            obs = data["obs"][:, i].numpy()
            np.testing.assert_array_equal(agent.explore(obs, rng), data["action"][:, i].numpy())


def test_uniform_warmup_is_still_there(tmp_path):
    config = apply_overrides(preset("smoke"), {"exploration_steps": 50, "total_steps": 20,
                                               "eval_every": 20, "save_buffer": True})
    train(config, tmp_path / "run", progress=False)
    actions = read_checkpoint(run_checkpoints(tmp_path / "run")[-1])["buffer"]["data"]["action"]
    rng = np.random.default_rng(config.seed)
    expected = np.stack([rng.uniform(-1.0, 1.0, (2, ACTION_DIM)).astype(np.float32)
                         for _ in range(10)], 1)
    np.testing.assert_array_equal(actions.numpy(), expected)


def test_extend_views_and_grown_agents_keep_the_bases_settings():
    base = agent_with(std_transform="clipped_exp", target_entropy=-3.0, extreme_test="total")
    w = base.composition.detach()[0]
    view = task_view(base.cfg, base.actor, copy.deepcopy(base.critic), w, 0.0)
    assert view.actor.std_transform == "clipped_exp" and view.target_entropy == -3.0
    assert view.cfg.extreme_test == "total" and view.cfg.init == base.cfg.init
    view.update(random_batch(1, 8))
    grown = assemble(base, base.actor, base.critic, base.critic_target, w, 0.0, 0)
    assert grown.cfg == base.cfg and grown.actor.std_transform == "clipped_exp"
