"""paco extend: subspace search, growth, no forgetting, sequences and bad input (real runs)."""

from __future__ import annotations

import copy
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import paco
from continual.extend import action_drift
from continual.growth import comp_layers, freeze_old_groups, grow, old_groups_equal
from continual.options import RECIPES
from continual.record import ExtensionRecord
from continual.report import auc, format_report, forward_transfer, reference_curve, steps_to
from continual.scoring import Score, Scorer, best_index, reaches
from continual.search import _ranks
from continual.stage import assemble
from paco.agent import MultiTaskSAC
from paco.checkpoint import (
    checkpoint_name,
    checkpoint_payload,
    read_checkpoint,
    run_checkpoints,
    save_checkpoint,
)
from paco.cli import main
from paco.config import EnvConfig, apply_overrides, preset
from paco.envs import ACTION_DIM, OBS_DIM
from paco.errors import PacoError


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Small nets on a shared 2-core CPU run much faster on one thread."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory) -> Path:
    """A trained smoke run: reach-v3 and push-v3, K=2, hidden [32, 32]."""
    run = tmp_path_factory.mktemp("smoke") / "run"
    assert main(["train", "--preset", "smoke", "--steps", "200", "--run-dir", str(run),
                 "--no-progress"]) == 0
    return run


def _extend(smoke: Path, out: Path, *args: str) -> dict:
    argv = ["extend", "--checkpoint", str(smoke), "--out", str(out), "--no-progress", *args]
    assert main(argv) == 0
    return json.loads((out / "extension.json").read_text())


def _agent_state(run: Path) -> dict[str, torch.Tensor]:
    return read_checkpoint(run_checkpoints(run)[-1])["agent"]


def _networks(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v for k, v in state.items() if k.startswith(("actor.", "critic"))}


def test_gradient_search_freezes_phi_and_learns_only_w_new(smoke, tmp_path):
    out = tmp_path / "ext"
    record = _extend(smoke, out, "--new-task", "reach-wall-v3", "--search", "gradient",
                     "--search-steps", "120", "--eval-every", "60", "--threshold", "1",
                     "--grow-groups", "0")
    stage = record["stages"][0]
    assert stage["decision"] == "subspace-below-threshold"
    assert stage["k_before"] == stage["k_after"] == 2
    assert stage["search"]["updates"] > 0
    old, new = _agent_state(smoke), _agent_state(out)
    for name, tensor in _networks(old).items():  # actor, critic and target: bit for bit
        assert torch.equal(tensor, new[name]), name
    assert new["composition"].shape == (3, 2)
    assert torch.equal(new["composition"][:2], old["composition"])
    assert torch.equal(new["log_alpha"][:2], old["log_alpha"])
    curve = stage["search"]["curve"]
    assert any(p["w"] != curve[0]["w"] for p in curve[1:]), "SAC did not move w_new"
    assert new["composition"][2].tolist() == stage["search"]["best"]["w"]
    assert paco.load(out).tasks == ["reach-v3", "push-v3", "reach-wall-v3"]


def test_finetune_trains_all_of_phi_on_the_new_task_and_changes_the_old_policies(smoke, tmp_path):
    out = tmp_path / "ft"
    record = _extend(smoke, out, "--new-task", "reach-wall-v3", "--method", "finetune",
                     "--search-steps", "60", "--grow-steps", "60", "--eval-every", "60",
                     "--threshold", "1")
    stage = record["stages"][0]
    assert record["options"]["method"] == "finetune"
    assert stage["decision"] == "finetuned" and stage["k_before"] == stage["k_after"] == 2
    assert stage["search"]["steps"] == 0 and stage["search"]["updates"] == 0  # candidates only
    tuned = stage["growth"]
    assert tuned["groups"] == 0 and tuned["steps"] == 120 and tuned["updates"] > 0
    assert [p["steps"] for p in tuned["curve"]] == [0, 60, 120]
    old, new = _agent_state(smoke), _agent_state(out)
    changed = [n for n, t in _networks(old).items() if not torch.equal(t, new[n])]
    assert any(n.startswith("actor.") for n in changed) and any(n.startswith("critic.") for n in changed)
    assert torch.equal(new["composition"][:2], old["composition"])  # old rows as they were
    assert stage["old_tasks"]["max_abs_action_diff"] > 0  # so their policies moved with Φ
    assert paco.load(out).tasks == ["reach-v3", "push-v3", "reach-wall-v3"]
    assert "fine-tuned" in format_report(ExtensionRecord.from_json(record))


def test_cmaes_growth_keeps_old_actions_bit_identical(smoke, tmp_path):
    old_file = run_checkpoints(smoke)[-1]
    digest = hashlib.sha256(old_file.read_bytes()).hexdigest()
    out = tmp_path / "ext"
    record = _extend(smoke, out, "--new-task", "reach-wall-v3", "--search", "cmaes",
                     "--search-steps", "300", "--threshold", "1", "--grow-groups", "2",
                     "--grow-steps", "100", "--eval-every", "50")
    stage = record["stages"][0]
    assert stage["decision"] == "grown"
    assert stage["search"]["generations"] >= 1
    assert (stage["k_before"], stage["k_after"]) == (2, 4)
    by_path = stage["old_tasks"]["action_diff_by_path"]
    assert set(by_path) == {"all_tasks_batch", "all_tasks_step", "one_task_batch", "one_task_step"}
    assert set(by_path.values()) == {0.0} and stage["old_tasks"]["max_abs_action_diff"] == 0.0
    assert stage["old_tasks"]["success_after"] == stage["old_tasks"]["success_before"]
    assert hashlib.sha256(old_file.read_bytes()).hexdigest() == digest  # old run untouched

    old, new = _agent_state(smoke), _agent_state(out)
    for name, tensor in _networks(old).items():  # old groups frozen, new groups appended
        assert new[name].shape[0] == tensor.shape[0] + 2
        assert torch.equal(new[name][:2], tensor), name
    w = new["composition"]
    assert torch.equal(w[:2, :2], old["composition"]) and not w[:2, 2:].any()

    before, after = paco.load(smoke), paco.load(out)
    assert after.num_groups == 4
    obs = torch.Generator().manual_seed(0)
    probe = torch.randn(2, 256, OBS_DIM, generator=obs)
    for t, task in enumerate(before.tasks):  # one task at a time, as paco.load users act
        a = before.act(probe[t].numpy(), task)
        b = after.act(probe[t].numpy(), task)
        assert np.abs(a - b).max() == 0.0
    batched = before.agent.act(probe, deterministic=True)  # all tasks at once, as in eval
    batched_new = after.agent.act(torch.cat([probe, probe[:1]]), deterministic=True)[:2]
    assert (batched - batched_new).abs().max().item() == 0.0


def test_growth_keeps_old_actions_on_every_path_at_quick_size():
    torch.manual_seed(0)
    cfg = preset("quick").agent
    old = MultiTaskSAC(cfg, 3, OBS_DIM, ACTION_DIM)
    with torch.no_grad():
        for layer in comp_layers(old.actor):  # distinct groups, as after training
            layer.weight.normal_(0.0, 0.1)
    actor = grow(old.actor, old.composition.detach()[0], groups=1)
    critic = grow(old.critic, old.composition.detach()[0], groups=1)
    new = assemble(old, actor, critic, critic, torch.randn(4), 0.0, 0)
    drift = action_drift(old, new, torch.randn(3, 64, OBS_DIM))
    assert drift["all_tasks_batch"] == drift["one_task_batch"] == 0.0
    assert drift == dict.fromkeys(drift, 0.0), drift


@pytest.mark.parametrize("fused", [False, True])
def test_growth_starts_at_best_point_and_adam_leaves_old_groups_alone(fused):
    cfg = preset("smoke").agent
    agent = MultiTaskSAC(cfg, 2, OBS_DIM, ACTION_DIM)
    w_best = torch.tensor([0.7, -1.3])
    grown = grow(agent.actor, w_best, groups=2)
    one_hot = torch.tensor([0.0, 0.0, 1.0, 0.0])
    obs = torch.randn(64, OBS_DIM)
    with torch.no_grad():
        assert torch.equal(grown.deterministic(obs, one_hot),
                           agent.actor.deterministic(obs, w_best))
    freeze_old_groups(grown, 2)
    start = [layer.weight[2:].detach().clone() for layer in comp_layers(grown)]
    opt = torch.optim.Adam(grown.parameters(), lr=1e-2, fused=fused)
    for _ in range(5):
        opt.zero_grad()
        grown.sample(obs, torch.tensor([0.3, 0.2, 1.0, 0.5]))[1].sum().backward()
        opt.step()
    for old, new, first in zip(comp_layers(agent.actor), comp_layers(grown), start, strict=True):
        assert torch.equal(new.weight[:2], old.weight) and torch.equal(new.bias[:2], old.bias)
        assert not torch.equal(new.weight[2:], first)  # the new groups did train


def test_a_failing_search_gives_up_and_growth_gets_its_steps(smoke, tmp_path):
    init, alpha = "fresh", "reset"
    record = _extend(smoke, tmp_path / "ext", "--new-task", "assembly-v3", "--search-steps", "200",
                     "--set", "extend.search_patience=60", "--eval-every", "60", "--threshold", "1",
                     "--grow-steps", "60", "--set", f"extend.grow_init={init}",
                     "--set", f"extend.grow_alpha={alpha}",
                     "--set", "extend.grow_w=one-hot")
    stage = record["stages"][0]
    assert stage["decision"] == "grown"
    # success 0 at the first evaluation past the patience: the search stops there, and
    # growth gets the 140 steps it left on top of its own 60
    assert stage["search"]["gave_up_at"] == stage["search"]["steps"] == 60
    assert stage["growth"]["steps"] == 200 and stage["steps"] == 260
    assert record["options"]["grow_init"] == init and record["options"]["grow_alpha"] == alpha
    # extend.grow_w=one-hot: 140 updates later w_new is still one-hot on the new group
    assert all(p["w"] == [0.0, 0.0, 1.0] for p in stage["growth"]["curve"])
    assert _agent_state(tmp_path / "ext")["composition"][2].tolist() == [0.0, 0.0, 1.0]
    assert stage["old_tasks"]["max_abs_action_diff"] == 0.0
    old, new = _agent_state(smoke), _agent_state(tmp_path / "ext")
    for name, tensor in _networks(old).items():
        assert torch.equal(new[name][:2], tensor), name


def test_search_patience_counts_from_the_last_rise_of_the_best_success():
    """extend.search_patience: the search gives up once its best success (the candidates' at step
    0) has not risen for that many steps; a higher return alone is no rise; 0 never stops."""
    from continual.search import SearchResult

    result = SearchResult(actor=None, critic=None, w=torch.zeros(2), score=Score(0.3, 10.0),
                          log_alpha=0.0, candidates=[], curve=[])
    for step, success, ret, stalled in [(5, 0.3, 50.0, False), (10, 0.1, 90.0, True),
                                        (15, 0.5, 0.0, False), (20, 0.4, 99.0, False),
                                        (25, 0.5, 99.0, True)]:
        result.improve(torch.full((2,), float(step)), Score(success, ret), step)
        assert result.stalled(step, patience=10) is stalled, step
        assert not result.stalled(step, patience=0)
    assert result.rose_at == 15 and result.score == Score(0.5, 99.0)
    assert result.w.tolist() == [25.0, 25.0]  # the tie on success is broken by the return


def test_search_start_candidate_begins_at_the_candidates_temperature(smoke, tmp_path):
    """extend.search_start=candidate: with no update, the new task keeps the best candidate's log α
    (its task's, or the mean of the old ones for the mean w); fresh starts at log 1 = 0."""
    base = paco.load(smoke).agent
    for start in ("candidate", "fresh"):
        record = _extend(smoke, tmp_path / start, "--new-task", "assembly-v3", "--search-steps",
                         "40", "--eval-every", "40", "--set", "extend.search_patience=0", "--threshold",
                         "1", "--grow-steps", "0", "--set", "extend.grow_alpha=search",
                         "--set", f"extend.search_start={start}")
        stage = record["stages"][0]
        assert stage["search"]["updates"] == 0
        chosen = next(i for i, c in enumerate(stage["search"]["candidates"]) if c["chosen"])
        log_alphas = torch.cat([base.log_alpha, base.log_alpha.mean(0, keepdim=True)]).detach()
        log_alpha = float(_agent_state(tmp_path / start)["log_alpha"][2])
        assert log_alpha == (float(log_alphas[chosen]) if start == "candidate" else 0.0)
    assert float(log_alphas.abs().min()) > 0  # the two starts differ


@pytest.mark.parametrize(("init", "alpha"), [("fresh", "reset"), ("best", "search")])
def test_growth_recipe_sets_the_new_groups_start_and_the_temperature(smoke, tmp_path, init,
                                                                     alpha):
    """With no growth steps, the new task's groups and α are where the recipe starts them."""
    record = _extend(smoke, tmp_path / "ext", "--new-task", "assembly-v3", "--search-steps", "60",
                     "--set", "extend.search_patience=60", "--eval-every", "60", "--threshold", "1",
                     "--grow-steps", "0", "--set", f"extend.grow_init={init}",
                     "--set", f"extend.grow_alpha={alpha}")
    stage = record["stages"][0]
    assert stage["search"]["updates"] > 0 and stage["growth"]["steps"] == 0
    assert stage["old_tasks"]["max_abs_action_diff"] == 0.0  # under every recipe
    state, base = _agent_state(tmp_path / "ext"), paco.load(smoke).agent
    w_best = torch.tensor(stage["search"]["best"]["w"])
    log_alpha = float(state["log_alpha"][2])
    if alpha == "reset":
        assert log_alpha == 0.0  # log(init_alpha = 1)
    else:
        assert log_alpha != 0.0  # where the search's 11 updates left it
    for i, layer in enumerate(comp_layers(base.actor)):
        weight = state[f"actor.net.layers.{i}.weight"][2]
        with torch.no_grad():
            at_best = layer.compose(w_best[None])[0][0]
        if init == "best":
            assert torch.equal(weight, at_best)  # θ_new = Φ w*: function preserving
        else:  # drawn as nn.Linear draws a new layer: U(±1/√fan_in), not Φ w*
            assert not torch.allclose(weight, at_best)
            assert weight.abs().max() <= 1 / weight.shape[0] ** 0.5


@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_every_growth_recipe_keeps_the_old_tasks_bit_identical(smoke, tmp_path, recipe):
    """The growth study's recipes, each with search and growth updates: the old tasks'
    groups, W rows and actions are unchanged."""
    record = _extend(smoke, tmp_path / "ext", "--new-task", "assembly-v3", "--search-steps", "60",
                     "--eval-every", "60", "--threshold", "1", "--grow-steps", "120",
                     "--recipe", recipe, "--set", "extend.search_patience=0")
    stage = record["stages"][0]
    assert stage["decision"] == "grown" and stage["growth"]["updates"] > 0
    assert stage["old_tasks"]["max_abs_action_diff"] == 0.0
    assert set(stage["old_tasks"]["action_diff_by_path"].values()) == {0.0}
    old, new = _agent_state(smoke), _agent_state(tmp_path / "ext")
    for name, tensor in _networks(old).items():
        assert torch.equal(new[name][:2], tensor), name  # the old groups, actor and critic
    assert torch.equal(new["composition"][:2, :2], old["composition"])
    assert not new["composition"][:2, 2:].any()  # the old tasks do not use the new group


def test_grow_critic_shared_starts_the_critics_new_groups_at_the_best_point(smoke, tmp_path):
    """extend.grow_critic=shared: each critic layer's new group is the base's critic composed at
    the search's best w, so the new task's Q starts as the shared critic's at that point."""
    record = _extend(smoke, tmp_path / "ext", "--new-task", "assembly-v3", "--search-steps", "60",
                     "--set", "extend.search_patience=60", "--eval-every", "60", "--threshold", "1",
                     "--grow-steps", "0", "--set", "extend.grow_init=best",
                     "--set", "extend.grow_critic=shared")
    stage = record["stages"][0]
    assert stage["old_tasks"]["max_abs_action_diff"] == 0.0
    state, base = _agent_state(tmp_path / "ext"), paco.load(smoke).agent
    w_best = torch.tensor(stage["search"]["best"]["w"])
    layers = [n for n in state if n.startswith("critic.") and n.endswith(".weight")
              and state[n].dim() == 3]
    assert len(layers) == len(comp_layers(base.critic))
    for name, layer in zip(layers, comp_layers(base.critic), strict=True):
        with torch.no_grad():
            weight, bias = layer.compose(w_best[None])
        assert torch.equal(state[name][:2], layer.weight)  # the old groups, untouched
        assert torch.equal(state[name][2], weight[0]), name
        assert torch.equal(state[name.removesuffix("weight") + "bias"][2], bias[0]), name


def test_search_start_candidate_trains_a_copy_of_the_shared_critic(smoke, tmp_path):
    """extend.search_start=candidate: the search's critic starts as the base's, composed at w_new;
    with extend.grow_critic=search, each critic layer's new group is that copy after the search's
    few Adam steps, composed at the best w (within lr per step of the base's composition),
    where a fresh search critic gives a new draw; the base's groups are untouched."""
    cfg = json.loads((smoke / "config.json").read_text())["config"]["agent"]
    base = paco.load(smoke).agent
    gaps = {}
    for search_start in ("candidate", "fresh"):
        out = tmp_path / search_start
        record = _extend(smoke, out, "--new-task", "assembly-v3", "--search-steps", "60",
                         "--set", "extend.search_patience=0", "--eval-every", "60", "--threshold", "1",
                         "--grow-steps", "0", "--set", "extend.grow_init=best",
                         "--set", "extend.grow_critic=search",
                         "--set", f"extend.search_start={search_start}")
        assert record["options"]["search_start"] == search_start
        stage = record["stages"][0]
        updates = stage["search"]["updates"]
        assert updates > 0 and stage["old_tasks"]["max_abs_action_diff"] == 0.0
        state, w_best = _agent_state(out), torch.tensor(stage["search"]["best"]["w"])
        layers = [n for n in state if n.startswith("critic.") and n.endswith(".weight")
                  and state[n].dim() == 3]
        gap = 0.0
        for name, layer in zip(layers, comp_layers(base.critic), strict=True):
            with torch.no_grad():
                weight, _ = layer.compose(w_best[None])
            assert torch.equal(state[name][:2], layer.weight)  # the old groups, untouched
            gap = max(gap, float((state[name][2] - weight[0]).abs().max()))
        gaps[search_start] = (gap, updates, float(w_best.abs().sum()))
    gap, updates, w_norm = gaps["candidate"]
    # an Adam step moves a weight by at most lr (1 - β1) / √(1 - β2) (default betas): ~3.2 lr
    adam_bound = cfg["critic_lr"] * 0.1 / 0.001 ** 0.5
    assert 0 < gap <= updates * adam_bound * w_norm  # trained from the composition
    assert gaps["fresh"][0] > 10 * gap  # a new draw is far from it


def test_grow_critic_fresh_draws_the_critics_new_groups_anew(smoke, tmp_path):
    """extend.grow_critic: the critic's new groups are the search's critic or a new draw; the actor
    and the old groups are the same either way."""
    states = {}
    for critic in ("search", "fresh"):
        record = _extend(smoke, tmp_path / critic, "--new-task", "assembly-v3", "--search-steps",
                         "60", "--set", "extend.search_patience=60", "--eval-every", "60", "--threshold",
                         "1", "--grow-steps", "0", "--set", "extend.grow_init=fresh",
                         "--set", f"extend.grow_critic={critic}")
        assert record["options"]["grow_critic"] == critic
        assert record["stages"][0]["old_tasks"]["max_abs_action_diff"] == 0.0
        states[critic] = _agent_state(tmp_path / critic)
    searched, fresh = states["search"], states["fresh"]
    for name in searched:
        if name.startswith("actor."):
            assert torch.equal(searched[name], fresh[name]), name
        elif name.startswith("critic.") and name.endswith(("weight", "bias")):
            assert torch.equal(searched[name][:2], fresh[name][:2]), name  # the old groups
            assert not torch.equal(searched[name][2], fresh[name][2]), name


def _reach_skill_checkpoint(path: Path) -> Path:
    """Two tasks whose first w is a hand-made reach controller (action = tanh(10·(goal −
    hand))), listed as reach-wall-v3; the second group is its negative, so the other
    candidates (w of push-v3, and the mean, which composes to zero) do not reach."""
    config = apply_overrides(preset("smoke"), {"env.tasks": ["reach-wall-v3", "push-v3"]})
    agent = MultiTaskSAC(config.agent, 2, OBS_DIM, ACTION_DIM)
    l0, l1, l2 = agent.actor.net.layers
    with torch.no_grad():
        for layer in (l0, l1, l2):
            layer.weight.zero_()
            layer.bias.zero_()
        for j in range(3):  # hidden units j and 3+j: relu(±(goal_j − hand_j))
            l0.weight[0, 36 + j, j], l0.weight[0, j, j] = 1.0, -1.0
            l0.weight[0, 36 + j, 3 + j], l0.weight[0, j, 3 + j] = -1.0, 1.0
            l2.weight[0, j, j], l2.weight[0, 3 + j, j] = 10.0, -10.0
        for j in range(6):
            l1.weight[0, j, j] = 1.0
        l2.bias[0, 4:] = -10.0  # smallest log-std
        for layer in (l0, l1, l2):
            layer.weight[1] = -layer.weight[0]
            layer.bias[1] = -layer.bias[0]
        agent.composition.copy_(torch.eye(2))
    file = path / checkpoint_name(0)
    save_checkpoint(file, checkpoint_payload(agent, config, list(config.env.tasks), 0, 0,
                                                np.random.default_rng(0)))
    return file


def test_new_task_solved_by_an_old_skill_is_found_by_candidates(tmp_path):
    ckpt = _reach_skill_checkpoint(tmp_path)
    out = tmp_path / "ext"
    assert main(["extend", "--checkpoint", str(ckpt), "--out", str(out), "--no-progress",
                 "--new-task", "reach-v3", "--eval-episodes", "3", "--search", "cmaes"]) == 0
    stage = json.loads((out / "extension.json").read_text())["stages"][0]
    assert stage["decision"] == "subspace" and stage["growth"] is None
    assert stage["search"]["steps"] == 0 and len(stage["search"]["curve"]) == 1
    chosen = [c for c in stage["search"]["candidates"] if c["chosen"]]
    assert [c["name"] for c in chosen] == ["w of reach-wall-v3"]
    assert chosen[0]["success"] >= 0.8 > max(
        c["success"] for c in stage["search"]["candidates"] if not c["chosen"])
    assert (stage["k_before"], stage["k_after"]) == (2, 2)
    w = _agent_state(out)["composition"]
    assert torch.equal(w[2], w[0])  # a copy of the old skill's w
    assert stage["success"] >= 0.8


def test_decision_rules_ties_and_zero_success():
    tie = [Score(0.6, 10.0), Score(0.6, 12.0), Score(0.6, 12.0), Score(0.2, 99.0)]
    assert best_index(tie) == 1  # same success: higher return, then the earliest
    zeros = [Score(0.0, 3.0), Score(0.0, 7.5), Score(0.0, 1.0)]
    assert best_index(zeros) == 1  # no success anywhere: the return alone ranks
    assert best_index([Score(0.0, 0.0)] * 3) == 0
    for scores in (tie, zeros):
        assert _ranks(scores).index(0.0) == best_index(scores)
    assert reaches(0.8, 0.8) and not reaches(0.79, 0.8)
    assert reaches(0.0, 0.0)  # threshold 0: the best candidate always counts as solved
    assert not reaches(0.0, 1e-9)  # zero success everywhere with threshold > 0: grow


def test_scorer_replays_the_same_episodes_on_every_call():
    torch.manual_seed(0)
    agent = MultiTaskSAC(preset("smoke").agent, 2, OBS_DIM, ACTION_DIM)
    env = EnvConfig(tasks=("reach-v3",), episode_length=30)
    scorer = Scorer("reach-v3", env, env_seed=3, episodes=2, reset_seed=11)
    try:
        ws = agent.composition.detach()
        first, again = scorer(agent.actor, ws), scorer(agent.actor, ws)
        alone = scorer(agent.actor, ws[1:])
    finally:
        scorer.close()
    assert first == again  # same goals and resets: the very same returns
    # each env copy plays the same episodes whatever N is (a batch of another size may
    # round the actions differently in the last bit)
    assert alone[0].success == first[1].success
    assert alone[0].ret == pytest.approx(first[1].ret, rel=1e-6)
    assert first[0].ret != first[1].ret  # the two w really act differently
    assert scorer.env_steps == (2 + 2 + 1) * 2 * 30


def test_steps_to_threshold_is_the_first_point_at_or_above_it():
    curve = [(10_000, 0.9), (0, 0.0), (5_000, 0.8), (15_000, 0.2)]  # unsorted on purpose
    assert steps_to(curve, 0.8) == 5_000
    assert steps_to(curve, 0.85) == 10_000
    assert steps_to(curve, 0.95) is None


def test_forward_transfer_is_the_normalised_area_between_curves(tmp_path):
    assert auc([(0, 1.0)], 100) == 1.0
    assert auc([(0, 0.0), (100, 1.0)], 100) == pytest.approx(0.5)
    assert auc([(50, 1.0)], 100) == pytest.approx(0.75)  # starts from 0 at step 0, then flat
    assert auc([(0, 0.0), (200, 1.0)], 100) == pytest.approx(0.25)  # cut at the budget
    ours, scratch = [(0, 1.0)], [(0, 0.0), (100, 1.0)]
    assert forward_transfer(ours, scratch, 100) == pytest.approx(1.0)
    assert forward_transfer(scratch, scratch, 100) == pytest.approx(0.0)
    assert forward_transfer(ours, ours, 100) is None

    run = tmp_path / "scratch"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"tasks": ["reach-wall-v3"]}))
    (run / "metrics.csv").write_text(
        "env_steps,updates,mean_success,success_reach-wall-v3\n50,0,0.0,0.0\n100,50,1.0,1.0\n")
    assert reference_curve(run) == ("reach-wall-v3", [(50.0, 0.0), (100.0, 1.0)])
    # a row without this task's column (empty cell) is left out; junk is a clear error
    with open(run / "metrics.csv", "a") as f:
        f.write("150,100,0.5,\n")
    assert reference_curve(run)[1] == [(50.0, 0.0), (100.0, 1.0)]
    with open(run / "metrics.csv", "a") as f:
        f.write("200,150,0.5,high\n")
    with pytest.raises(PacoError, match="not a number"):
        reference_curve(run)
    (run / "config.json").write_text("[1, 2]")
    with pytest.raises(PacoError, match="not a readable paco run folder"):
        reference_curve(run)


def test_forward_transfer_takes_the_reference_at_the_extensions_steps_and_never_past_its_end():
    from continual.report import matched_curves

    # the extension evaluated every 10k, the reference every 5k: only the 10k points count
    ours = [(0, 0.0), (10, 0.0), (20, 0.0), (30, 1.0), (40, 1.0)]
    theirs = [(x, 1.0 if x in (15, 25, 35) else 0.0) for x in range(5, 41, 5)]
    mine, ref, span = matched_curves(ours, theirs, 40)
    assert span == 40 and [x for x, _ in ref] == [10, 20, 30, 40] and mine == ours
    assert forward_transfer(ours, theirs, 40) == pytest.approx((0.375 - 0.0) / 1.0)
    # a reference that stopped at 60 of a 120 budget is compared over 60 only; the extension
    # (solved with no learning, one point) is held, as its policy no longer changes
    stopped = [(5, 0.0)] + [(x, 1.0) for x in range(10, 61, 5)]
    mine, ref, span = matched_curves([(0, 1.0)], stopped, 120)
    assert span == 60 and mine[-1] == (60, 1.0) and ref == stopped
    ref_auc = (2.5 + 50) / 60  # 0 at 0 and 5, a ramp to 1 at 10, then 1 to 60
    assert auc(ref, 60) == pytest.approx(ref_auc)
    assert forward_transfer([(0, 0.5)], stopped, 120) == pytest.approx((0.5 - ref_auc) / (1 - ref_auc))
    # a reference evaluated off the extension's grid is refused, naming the step
    with pytest.raises(ValueError, match="no evaluation at step 10"):
        matched_curves(ours, [(x, 0.0) for x in (15, 40)], 40)


def test_a_reference_off_the_stages_grid_is_refused_before_training(smoke, tmp_path, capsys):
    ref = tmp_path / "coarse"
    ref.mkdir()
    (ref / "config.json").write_text(json.dumps({"tasks": ["reach-wall-v3"]}))
    (ref / "metrics.csv").write_text("env_steps,success_reach-wall-v3\n120,0.5\n240,0.5\n")
    _one_line_error(capsys, ["extend", "--checkpoint", str(smoke), "--new-task", "reach-wall-v3",
                             "--search-steps", "240", "--eval-every", "60", "--reference",
                             str(ref), "--out", str(tmp_path / "out")],
                    "no evaluation at step 60", "--eval-every 60")
    assert not (tmp_path / "out").exists()


def test_two_references_of_one_task_are_refused(smoke, tmp_path, capsys):
    runs = []
    for name in ("ref-a", "ref-b"):
        ref = tmp_path / name
        ref.mkdir()
        (ref / "config.json").write_text(json.dumps({"tasks": ["reach-wall-v3"]}))
        (ref / "metrics.csv").write_text("env_steps,success_reach-wall-v3\n60,0.5\n")
        runs += ["--reference", str(ref)]
    _one_line_error(capsys, ["extend", "--checkpoint", str(smoke), "--new-task", "reach-wall-v3",
                             *runs, "--out", str(tmp_path / "out")],
                    "both train reach-wall-v3", "one per task")
    assert not (tmp_path / "out").exists()


def test_sequence_writes_forgetting_matrix_and_forward_transfer(smoke, tmp_path):
    ref = tmp_path / "scratch"
    ref.mkdir()
    (ref / "config.json").write_text(json.dumps({"tasks": ["reach-wall-v3"]}))
    (ref / "metrics.csv").write_text("env_steps,success_reach-wall-v3\n60,0.5\n120,0.5\n")
    out = tmp_path / "seq"
    record = _extend(smoke, out, "--new-task", "reach-wall-v3", "--new-task", "button-press-v3",
                     "--search-steps", "60", "--eval-every", "60", "--grow-steps", "60",
                     "--threshold", "1", "--reference", str(ref))
    matrix = record["forgetting_matrix"]
    tasks = ["reach-v3", "push-v3", "reach-wall-v3", "button-press-v3"]
    assert matrix["tasks"] == tasks
    assert matrix["stages"] == ["base", "reach-wall-v3", "button-press-v3"]
    rows = matrix["success"]
    assert [[x is None for x in row] for row in rows] == [
        [False, False, True, True], [False, False, False, True], [False] * 4]
    assert rows[0][:2] == rows[1][:2] == rows[2][:2] and rows[1][2] == rows[2][2]
    assert [s["k_after"] for s in record["stages"]] == [3, 4]
    assert list(record["stages"][1]["old_tasks"]["success_before"]) == tasks[:3]
    assert all(s["old_tasks"]["max_abs_action_diff"] == 0.0 for s in record["stages"])
    transfer = record["forward_transfer"]
    assert transfer["per_task"] == {"reach-wall-v3": record["stages"][0]["forward_transfer"],
                                    "button-press-v3": None}  # no reference for the second
    first = record["stages"][0]
    points = first["search"]["curve"] + (first["growth"]["curve"] if first["growth"] else [])
    # over the search + growth budget of 120 steps the reference's AUC is
    # (60 · 0.25 + 60 · 0.5) / 120 = 0.375 (it starts from 0 at step 0)
    own = auc([(p["steps"], p["success"]) for p in points], 120)
    expected = (own - 0.375) / (1 - 0.375)
    assert first["forward_transfer"] == pytest.approx(expected)
    assert first["forward_transfer_steps"] == 120
    assert transfer["mean"] == pytest.approx(expected)
    assert paco.load(out).tasks == tasks
    assert len(run_checkpoints(out)) == 1

    # Continual World's metrics from the matrix, and PaCo's price in floats: each grown group
    # adds one copy of every compositional layer's weights and biases to the actor's Φ
    metrics = record["metrics"]
    assert metrics["forgetting"] == pytest.approx(
        {t: [rows[0], rows[0], rows[1], rows[2]][j][j] - rows[2][j] for j, t in enumerate(tasks)})
    assert metrics["average_success"] == pytest.approx(sum(rows[2]) / 4)
    ext = _agent_state(out)
    actor = sum(t.numel() for n, t in ext.items() if n.startswith("actor."))
    assert record["stages"][-1]["policy_floats"] == actor + 4 * 4  # Φ (K = 4) + W (4 × 4)
    base = _agent_state(smoke)
    per_group = sum(t[0].numel() for n, t in base.items() if n.startswith("actor."))
    assert record["base_policy_floats"] == 2 * per_group + 2 * 2  # Φ (K = 2) + W (2 × 2)
    assert record["stages"][0]["policy_floats"] == 3 * per_group + 3 * 3

    # paco analyze reads the report as paco extend wrote it
    assert main(["analyze", "--continual", str(out)]) == 0
    table = np.genfromtxt(out / "analysis" / "forgetting.csv", delimiter=",", skip_header=1)[:, 1:]
    np.testing.assert_allclose(table, 100 * np.array(rows, dtype=float), atol=0.05)


def _one_line_error(capsys, argv: list[str], *expected: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("paco extend: error: "), err
    for text in expected:
        assert text in err[0], err[0]


def test_a_sequence_skips_the_tasks_the_checkpoint_has(smoke, capsys):
    from continual.extend import load_base, new_task_list
    from continual.options import SEQUENCES

    base = load_base(run_checkpoints(smoke)[-1])
    cw10 = list(SEQUENCES["cw10"])
    known = [t for t in cw10 if t in base.tasks]
    assert known  # the smoke preset shares push-v3 with CW10
    assert new_task_list(cw10, base, sequence="cw10") == [t for t in cw10 if t not in known]
    assert f"note: cw10: skipping {', '.join(known)}, already in" in capsys.readouterr().err
    with pytest.raises(PacoError, match="every task of mine is already in"):
        new_task_list(list(base.tasks), base, sequence="mine")
    with pytest.raises(PacoError, match="is already in"):
        new_task_list(cw10, base)


def test_cpu5_is_five_new_tasks_for_the_quick_base(capsys):
    from continual.extend import load_base, new_task_list
    from continual.options import SEQUENCES

    base = load_base(Path("quick"))
    assert new_task_list(list(SEQUENCES["cpu5"]), base, sequence="cpu5") == list(SEQUENCES["cpu5"])
    assert "skipping" not in capsys.readouterr().err


def test_bad_inputs_are_one_line_errors(smoke, tmp_path, capsys):
    base = ["extend", "--checkpoint", str(smoke), "--out", str(tmp_path / "o"), "--no-progress"]
    _one_line_error(capsys, [*base, "--new-task", "drawer-clse-v3"],
                    "unknown task", "drawer-close-v3")
    _one_line_error(capsys, [*base, "--new-task", "push-v3"], "already in", "paco eval")
    _one_line_error(capsys, [*base, "--new-task", "reach-wall-v3", "--new-task", "faucet-open-v3",
                             "--grow-groups", "1000"], "past the limit of 1024")
    for bad in ("1.5", "-0.1", "nan"):
        _one_line_error(capsys, [*base, "--new-task", "reach-wall-v3", "--threshold", bad],
                        "--threshold must be in [0, 1]")
    other = ["--new-task", "reach-wall-v3"]
    _one_line_error(capsys, ["extend", "--checkpoint", str(tmp_path / "nope"), *other],
                    "not found")

    good = read_checkpoint(run_checkpoints(smoke)[-1])
    broken = tmp_path / "broken.ckpt"
    raw = bytearray(run_checkpoints(smoke)[-1].read_bytes())
    raw[-10] ^= 0xFF
    broken.write_bytes(bytes(raw))
    _one_line_error(capsys, ["extend", "--checkpoint", str(broken), *other], "corrupted")

    reshaped = dict(good, config={**good["config"],
                                  "agent": {**good["config"]["agent"], "hidden": [64, 64]}})
    save_checkpoint(tmp_path / "shape.ckpt", reshaped)
    _one_line_error(capsys, ["extend", "--checkpoint", str(tmp_path / "shape.ckpt"), *other],
                    "does not fit")

    mtsac = apply_overrides(preset("smoke"), {"agent.variant": "mtsac"})
    agent = MultiTaskSAC(mtsac.agent, 2, OBS_DIM, ACTION_DIM)
    save_checkpoint(tmp_path / "mtsac.ckpt",
                    checkpoint_payload(agent, mtsac, list(mtsac.env.tasks), 0, 0,
                                       np.random.default_rng(0)))
    _one_line_error(capsys, ["extend", "--checkpoint", str(tmp_path / "mtsac.ckpt"), *other],
                    "mtsac")

    full = tmp_path / "full"
    full.mkdir()
    (full / "x").write_text("")
    _one_line_error(capsys, ["extend", "--checkpoint", str(smoke), "--out", str(full), *other],
                    "not empty")
    _one_line_error(capsys, ["extend", "--checkpoint", str(smoke), "--out",
                             str(smoke / "inside"), *other], "inside the checkpoint's run")
    with pytest.raises(SystemExit) as stop:
        main(["extend", "--checkpoint", str(smoke)])
    assert stop.value.code == 2
    assert "--new-task" in capsys.readouterr().err


def _large_value_base(smoke: Path, tmp_path: Path, shift: float = 1e5) -> Path:
    """The smoke run with its critics' values shifted up by ``shift`` (output biases of every
    group), as a long-trained base's critic predicts large returns: on a new task its TD error
    starts far above ε, which is what masked every update of `paco extend` on a quick base."""
    ckpt = read_checkpoint(run_checkpoints(smoke)[-1])
    state = dict(ckpt["agent"])
    for name in list(state):
        if name.startswith(("critic.", "critic_target.")) and name.endswith("layers.2.bias"):
            state[name] = state[name] + shift
    run = tmp_path / "large-q"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text((smoke / "config.json").read_text())
    save_checkpoint(run / "checkpoints" / checkpoint_name(ckpt["env_steps"]),
                    ckpt | {"agent": state})
    return run


def test_extend_learns_on_a_base_whose_loss_starts_above_epsilon(smoke, tmp_path, capsys):
    base = _large_value_base(smoke, tmp_path)
    out = tmp_path / "ext"
    record = _extend(base, out, "--new-task", "reach-wall-v3", "--search-steps", "120",
                     "--grow-steps", "120", "--eval-every", "40", "--threshold", "1",
                     "--eval-episodes", "1", "--set", "extend.search_patience=0",
                     "--set", "extend.grow_w=learned")
    # (w_new learns after growth here, so that its moving shows growth's updates work)
    # --no-progress still says what happens: a line per phase and per evaluation, in order
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("[1/1] reach-wall")]
    said = [ln.split(": ", 1)[1].split(" ")[0] for ln in lines]
    assert said == ["candidates", "gradient", "search", "search", "search", "search", "growth",
                    "growth", "growth", "growth", "growth"], lines
    stage = record["stages"][0]
    search, growth = stage["search"], stage["growth"]
    eps = preset("smoke").agent.extreme_loss_threshold
    # the new task's critic is its own, not the shared one: its loss starts small
    assert search["critic_loss_start"] < eps
    assert search["updates"] > 0 and search["masked_updates"] == 0
    assert growth["updates"] > 0 and growth["masked_updates"] == 0
    assert any(p["w"] != search["curve"][0]["w"] for p in search["curve"][1:]), "w_new stuck"
    assert any(p["w"] != growth["curve"][0]["w"] for p in growth["curve"][1:]), "growth stuck"
    assert stage["k_after"] == stage["k_before"] + 1
    old, new = _agent_state(base), _agent_state(out)
    for name in ("actor.net.layers.0.weight", "critic.q1.layers.2.bias"):
        assert torch.equal(new[name][:2], old[name]), name  # the old groups, bit for bit
    assert stage["old_tasks"]["max_abs_action_diff"] == 0.0

    report = format_report(ExtensionRecord.from_json(record))
    assert "masked as extreme;" in report and "WARNING" not in report
    stuck = json.loads(json.dumps(record))
    stuck["stages"][0]["growth"]["masked_updates"] = growth["updates"]
    assert f"all {growth['updates']} updates of the growth were masked" in \
        format_report(ExtensionRecord.from_json(stuck))


def test_growth_from_scratch_learns_update_for_update_as_a_new_one_group_sac():
    """The `scratch` recipe (fresh actor and critic groups, α reset, w_new one-hot and fixed)
    is, update for update, SAC on a new network: the grown view and a one-task, one-group
    agent that starts from the same draws make the same updates on the same batches, bit for
    bit (the frozen old groups enter with weight 0, which is exact)."""
    from dataclasses import replace

    from continual.sac import task_view
    from paco.agent import build_actor, build_critic
    from paco.config import VARIANTS, AgentConfig

    torch.manual_seed(0)
    cfg = AgentConfig(**VARIANTS["paco"], num_groups=3, hidden=(16, 16), batch_size=48)
    base = MultiTaskSAC(cfg, 3, OBS_DIM, ACTION_DIM)
    one = replace(cfg, num_groups=1)
    actor, critic = build_actor(one, 1, OBS_DIM, ACTION_DIM), build_critic(one, 1, OBS_DIM, ACTION_DIM)
    log_alpha = math.log(cfg.init_alpha)
    alone = task_view(cfg, copy.deepcopy(actor), copy.deepcopy(critic), torch.ones(1), log_alpha,
                      learns_w=False)
    grown_actor = grow(base.actor, torch.ones(1), 1, source=actor)
    grown_critic = grow(base.critic, torch.ones(1), 1, source=critic)
    freeze_old_groups(grown_actor, 3)
    freeze_old_groups(grown_critic, 3)
    grown = task_view(cfg, grown_actor, grown_critic, torch.tensor([0.0, 0.0, 0.0, 1.0]),
                      log_alpha, learns_w=False)

    g = torch.Generator().manual_seed(1)
    for step in range(25):
        batch = {"obs": torch.randn(1, 16, OBS_DIM, generator=g),
                 "action": torch.rand(1, 16, ACTION_DIM, generator=g) * 2 - 1,
                 "reward": torch.rand(1, 16, generator=g),
                 "next_obs": torch.randn(1, 16, OBS_DIM, generator=g),
                 "done": torch.zeros(1, 16)}
        torch.manual_seed(100 + step)
        a = alone.update(batch)
        torch.manual_seed(100 + step)
        b = grown.update(batch)
        for key in ("critic_loss", "actor_loss"):
            torch.testing.assert_close(b[key], a[key], rtol=0, atol=0)
    for name in ("actor", "critic", "critic_target"):
        for mine, theirs in zip(comp_layers(getattr(grown, name)), comp_layers(getattr(alone, name)),
                                strict=True):
            torch.testing.assert_close(mine.weight[3:], theirs.weight, rtol=0, atol=0)
            torch.testing.assert_close(mine.bias[3:], theirs.bias, rtol=0, atol=0)
    torch.testing.assert_close(grown.log_alpha, alone.log_alpha, rtol=0, atol=0)
    assert old_groups_equal(base.actor, grown.actor) and old_groups_equal(base.critic, grown.critic)


def test_resume_continues_an_interrupted_sequence_as_if_never_stopped(smoke, tmp_path):
    """A sequence killed during its second stage, then resumed, ends as the uninterrupted
    one does: the same second stage, the same checkpoint, bit for bit."""
    import os
    import subprocess
    import sys
    import time

    steps = ["--search-steps", "60", "--eval-every", "60", "--grow-steps", "60", "--threshold", "1",
             "--recipe", "scratch", "--set", "extend.search_patience=0"]
    tasks = ["--new-task", "reach-wall-v3", "--new-task", "button-press-v3"]
    whole = _extend(smoke, tmp_path / "whole", *tasks, *steps)

    cut = tmp_path / "cut"
    argv = [sys.executable, "-m", "paco.cli", "extend", "--checkpoint", str(smoke), "--out",
            str(cut), "--no-progress", *tasks, *steps]
    proc = subprocess.Popen(argv, env=os.environ | {"OMP_NUM_THREADS": "1"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    while not (cut / "extension.json").exists() and proc.poll() is None:
        time.sleep(0.02)
    proc.kill()  # the machine is lost during the second stage
    proc.wait()
    report = json.loads((cut / "extension.json").read_text())
    assert [s["task"] for s in report["stages"]] == ["reach-wall-v3"], "killed too late"

    # the report's options are kept (its recipe too): another one is refused
    assert main(["extend", "--resume", str(cut), "--search-steps", "100"]) == 2
    assert main(["extend", "--resume", str(cut), "--recipe", "keep"]) == 2
    assert main(["extend", "--resume", str(cut), "--set", "extend.grow_w=learned"]) == 2
    moved = tmp_path / "moved"  # as a folder committed on one machine, resumed on another
    cut.rename(moved)
    cut = moved
    assert main(["extend", "--resume", str(cut), "--no-progress"]) == 0
    assert json.loads((cut / "extension.json").read_text())["report"] == str(cut / "extension.json")
    resumed = json.loads((cut / "extension.json").read_text())
    assert resumed["format"] == 2 and resumed["options"]["recipe"] == "scratch"
    assert resumed["options"]["search_patience"] == 0 and resumed["options"]["grow_critic"] == "fresh"
    for key in ("options", "forgetting_matrix", "metrics", "new_tasks", "base_checkpoint",
                "references"):
        assert resumed[key] == whole[key], key
    for a, b in zip(resumed["stages"], whole["stages"], strict=True):
        assert {k: v for k, v in a.items() if k != "wall_time_s"} == \
            {k: v for k, v in b.items() if k != "wall_time_s"}
    ours, theirs = _agent_state(cut), _agent_state(tmp_path / "whole")
    assert ours.keys() == theirs.keys()
    assert all(torch.equal(ours[k], theirs[k]) for k in ours)
    assert main(["extend", "--resume", str(cut)]) == 2  # nothing left to learn
    assert main(["extend", "--resume", str(smoke)]) == 2  # a trained run, not an extension
    assert main(["extend", "--resume", str(cut), "--checkpoint", str(smoke)]) == 2
