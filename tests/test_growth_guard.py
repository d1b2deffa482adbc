"""Zero forgetting for every registered network: growth freezes, and the forgetting check
compares, every old parameter, the learnable ones outside the compositional layers (here a
layer norm's) included; a network holding buffers is refused."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import torch
from torch import Tensor, nn

from continual.extend import Base, action_drift, load_base
from continual.growth import freeze_old_groups, grow, old_groups_equal, refuse_unfreezable, with_old_groups
from continual.sac import TaskLearner, task_view
from continual.stage import assemble
from paco.agent import MultiTaskSAC
from paco.checkpoint import read_checkpoint, run_checkpoints
from paco.cli import main
from paco.envs import OBS_DIM
from paco.errors import PacoError
from paco.nn import NETWORKS, CompositionalMLP, NetworkSpec

NEW_TASK = "reach-wall-v3"


class LearnedNormMLP(CompositionalMLP):
    """The README's example network with a learnable layer norm after each hidden layer."""

    norm: type[nn.Module] = nn.LayerNorm

    def __init__(self, in_features: int, hidden: list[int], out_features: int, num_groups: int):
        super().__init__(in_features, hidden, out_features, num_groups)
        self.norms = nn.ModuleList(self.norm(size) for size in hidden)

    def normed(self, i: int, x: Tensor) -> Tensor:
        return self.norms[i](x)

    def forward(self, x: Tensor, w: Tensor) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x, w)
            if i < len(self.norms):
                x = torch.relu(self.normed(i, x))
        return x


class BatchNormMLP(LearnedNormMLP):
    """A network with buffers (batch norm's running statistics), which growth cannot freeze."""

    norm = nn.BatchNorm1d

    def normed(self, i: int, x: Tensor) -> Tensor:  # over every task's samples at once
        return self.norms[i](x.flatten(0, -2)).view_as(x)


@pytest.fixture(scope="module", autouse=True)
def registered():
    """The two networks in `NETWORKS`, as the README's recipe registers a new one; and one
    thread (small nets on a shared CPU)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    for name, net in (("learned_norm", LearnedNormMLP), ("batch_norm", BatchNormMLP)):
        NETWORKS[name] = NetworkSpec(net, learned_w=True, layers=lambda n: list(n.layers))
    yield
    del NETWORKS["learned_norm"], NETWORKS["batch_norm"]
    torch.set_num_threads(threads)


def _train(run: Path, network: str, steps: int) -> Path:
    assert main(["train", "--preset", "smoke", "--steps", str(steps), "--set",
                 f"agent.network={network}", "--run-dir", str(run), "--no-progress",
                 "--no-tensorboard"]) == 0
    return run


@pytest.fixture(scope="module")
def base_run(tmp_path_factory) -> Path:
    """A trained smoke run of the layer norm network (reach and push, K = 2)."""
    return _train(tmp_path_factory.mktemp("norm") / "run", "learned_norm", 200)


def _norm_weights(module: nn.Module) -> list[Tensor]:
    return [m.weight for m in module.modules() if isinstance(m, nn.LayerNorm)]


def _grown_view(base: Base) -> MultiTaskSAC:
    """The stage's growth, done as `continual.stage` does it: one new group per layer, the
    old ones frozen, w_new one-hot on the new group."""
    agent, k = base.agent, base.agent.cfg.num_groups
    w_best = agent.composition.detach().mean(0)
    actor, critic = grow(agent.actor, w_best, 1), grow(agent.critic, w_best, 1)
    freeze_old_groups(actor, k)
    freeze_old_groups(critic, k)
    w_new = torch.zeros(k + 1)
    w_new[k] = 1.0
    return task_view(agent.cfg, actor, critic, w_new, 0.0)


def test_growth_keeps_a_layer_norm_networks_old_tasks_bit_identical(base_run):
    base = load_base(base_run)
    agent = base.agent
    assert all(not torch.equal(w, torch.ones_like(w)) for w in _norm_weights(agent.actor))  # trained
    probe = torch.randn(2, 32, OBS_DIM, generator=torch.Generator().manual_seed(0))
    before = agent.act(probe, deterministic=True)
    view = _grown_view(base)
    for name, p in [*view.actor.named_parameters(), *view.critic.named_parameters()]:
        assert p.requires_grad == ("layers." in name), name  # the norms are frozen
    in_optimisers = {id(p) for opt in view.optimizers().values() for g in opt.param_groups
                     for p in g["params"]}
    assert not in_optimisers & {id(w) for w in _norm_weights(view.actor) + _norm_weights(view.critic)}
    new_group = view.actor.net.layers[0].weight[-1].detach().clone()

    learner = TaskLearner(NEW_TASK, base.config.env, env_seed=3, capacity=64, batch=16, warmup=16,
                          reset_seed=5)
    updates = [stats for _ in range(24) if (stats := learner.step(view)) is not None]
    learner.close()
    assert len(updates) == 9
    assert not torch.equal(view.actor.net.layers[0].weight[-1], new_group)  # the new group learned
    assert old_groups_equal(agent.actor, view.actor) and old_groups_equal(agent.critic, view.critic)

    target = with_old_groups(agent.critic_target, view.critic_target)
    assert old_groups_equal(agent.critic_target, target)
    new = assemble(agent, view.actor, view.critic, target, view.composition.detach()[0], 0.0, 0)
    after = new.act(torch.cat([probe, probe[:1]]), deterministic=True)[:2]
    assert torch.equal(after, before)
    drift = action_drift(agent, new, probe)
    assert drift == dict.fromkeys(drift, 0.0), drift


def _smallest_change(t: Tensor) -> None:
    """Move the largest entry of ``t`` one float away from 0 (an entry of 0 to the smallest
    normal float: paco flushes subnormals to zero, so no smaller change is visible)."""
    flat = t.view(-1)
    i = flat.abs().argmax()
    away = torch.nextafter(flat[i], flat[i].sign() * float("inf"))
    flat[i] = away if flat[i] != 0 else torch.finfo(t.dtype).tiny


@torch.no_grad()
def test_the_check_reports_any_old_parameter_changed_by_hand(base_run):
    agent = load_base(base_run).agent
    for old in (agent.actor, agent.critic):
        grown = grow(old, agent.composition.detach()[0], 2)
        assert old_groups_equal(old, grown)
        names = [name for name, _ in grown.named_parameters()]
        assert any("norms" in name for name in names)
        for name in names:
            changed = copy.deepcopy(grown)
            _smallest_change(changed.get_parameter(name))
            assert not old_groups_equal(old, changed), name
            if "layers." in name:  # a change in a new group is no forgetting
                new_only = copy.deepcopy(grown)
                new_only.get_parameter(name)[-1].add_(1.0)
                assert old_groups_equal(old, new_only), name


def test_extend_on_a_layer_norm_base_leaves_its_old_tasks_and_norms_as_they_were(base_run, tmp_path):
    out = tmp_path / "ext"
    assert main(["extend", "--checkpoint", str(base_run), "--out", str(out), "--no-progress",
                 "--new-task", NEW_TASK, "--search", "cmaes", "--search-steps", "0",
                 "--threshold", "1", "--grow-groups", "1", "--grow-steps", "80",
                 "--eval-every", "40", "--no-tensorboard"]) == 0
    stage = json.loads((out / "extension.json").read_text())["stages"][0]
    assert stage["decision"] == "grown" and stage["growth"]["updates"] > 0
    assert stage["old_tasks"]["max_abs_action_diff"] == 0.0
    old = read_checkpoint(run_checkpoints(base_run)[-1])["agent"]
    new = read_checkpoint(run_checkpoints(out)[-1])["agent"]
    norms = [name for name in old if ".norms." in name]
    assert norms and all(name.startswith(("actor.", "critic.", "critic_target.")) for name in norms)
    for name in norms:  # the target critic's included
        assert torch.equal(new[name], old[name]), name


def test_a_base_whose_networks_hold_buffers_is_refused_in_one_line(tmp_path, capsys):
    run = _train(tmp_path / "run", "batch_norm", 60)
    capsys.readouterr()
    assert main(["extend", "--checkpoint", str(run), "--out", str(tmp_path / "ext"),
                 "--no-progress", "--new-task", NEW_TASK]) == 2
    err = capsys.readouterr().err
    assert "cannot freeze the buffers" in err and "actor.net.norms.0.running_mean" in err
    assert "critic.q1.norms.1.num_batches_tracked" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "ext").exists()


def test_the_shipped_networks_hold_no_buffers():
    """Every network paco ships can be extended: the refusal is for added ones only."""
    for name in ("compositional", "onehot"):
        net = NETWORKS[name].build(OBS_DIM, [8], 4, 2)
        refuse_unfreezable(name, actor=net)
    with pytest.raises(PacoError, match="actor.norms.0.running_var"):
        refuse_unfreezable("x", actor=BatchNormMLP(OBS_DIM, [8], 4, 2))
