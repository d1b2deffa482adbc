"""The speed code's safety: NumPy acting only where it computes the torch actor; the settings
that replaced ``agent.variant``."""

import warnings

import numpy as np
import pytest
import torch
from test_new_network import LayerNormCompositionalMLP  # what a researcher might write

from paco.agent import MultiTaskSAC
from paco.config import VARIANTS, apply_overrides, from_dict, preset, to_dict, variant_name
from paco.errors import PacoError
from paco.nn import CompositionalMLP

T = 2


def smoke_agent(**settings) -> MultiTaskSAC:
    torch.manual_seed(0)
    cfg = apply_overrides(preset("smoke"), settings).agent
    return MultiTaskSAC(cfg, T, 39, 4)


def observations() -> np.ndarray:
    return np.random.default_rng(0).normal(size=(T, 39)).astype(np.float32)


@pytest.mark.parametrize("variant", ["paco", "mtsac"])
def test_numpy_acting_is_used_where_it_matches(variant):
    agent = smoke_agent(**{"agent.variant": variant})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert agent.numpy_actor.matches_torch()
        actions = agent.explore(observations(), np.random.default_rng(5))
    np.testing.assert_allclose(actions, agent._explore_in_torch(observations(),
                                                                np.random.default_rng(5)),
                               rtol=1e-5, atol=1e-6)


def test_a_new_network_class_falls_back_to_torch_with_a_warning():
    agent = smoke_agent()
    old = agent.actor.net
    agent.actor.net = LayerNormCompositionalMLP(39, [32, 32], 8, old.layers[0].num_groups)
    agent.actor.net.load_state_dict(old.state_dict())
    with pytest.warns(UserWarning, match="NumpyActor does not compute this actor"):
        actions = agent.explore(observations(), np.random.default_rng(5))
    expected = agent._explore_in_torch(observations(), np.random.default_rng(5))
    np.testing.assert_array_equal(actions, expected)
    with pytest.raises(RuntimeError, match="torch"):
        agent.numpy_actor.mean_and_log_std(observations())


def test_an_edited_forward_of_the_known_class_is_caught_by_the_parity_check(monkeypatch):
    """Same class, new forward: the probe comparison, not the type check, catches it."""
    agent = smoke_agent()
    monkeypatch.setattr(CompositionalMLP, "forward", LayerNormCompositionalMLP.forward)
    with pytest.warns(UserWarning, match="NumpyActor does not compute"):
        actions = agent.explore(observations(), np.random.default_rng(5))
    np.testing.assert_array_equal(actions, agent._explore_in_torch(observations(),
                                                                   np.random.default_rng(5)))


def test_growing_phi_rebuilds_the_views_and_checks_them_again():
    from continual.growth import grow

    agent = smoke_agent()
    assert agent.numpy_actor.matches_torch()
    w = agent.composition.detach()
    with torch.no_grad():
        agent.actor = grow(agent.actor, w[0], 1)
        agent.composition = torch.nn.Parameter(torch.cat([w, torch.zeros(T, 1)], dim=1))
    parity = agent.numpy_actor._parity
    checks = []
    agent.numpy_actor._parity = lambda: checks.append(1) or parity()
    assert agent.numpy_actor.matches_torch() and checks == [1]
    mean, _ = agent.numpy_actor.mean_and_log_std(observations())
    assert mean.shape == (T, 4) and checks == [1]  # unchanged tensors: no second check
    np.testing.assert_allclose(agent.explore(observations(), np.random.default_rng(5)),
                               agent._explore_in_torch(observations(), np.random.default_rng(5)),
                               rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", list(VARIANTS))
def test_each_variant_is_two_settings_and_old_configs_map_to_them(name):
    cfg = apply_overrides(preset("smoke"), {"agent.variant": name})
    assert {"network": cfg.agent.network, "extreme_loss": cfg.agent.extreme_loss} == VARIANTS[name]
    assert variant_name(cfg.agent) == name
    old = to_dict(cfg)
    del old["agent"]["network"], old["agent"]["extreme_loss"]
    old["agent"]["variant"] = name  # a config.json written before the two keys
    assert from_dict(old) == cfg


def test_a_pair_without_a_shorthand_is_named_by_its_settings_and_bad_names_are_refused():
    cfg = apply_overrides(preset("smoke"), {"agent.network": "onehot",
                                            "agent.extreme_loss": "mask"})
    assert variant_name(cfg.agent) == "onehot+mask"
    with pytest.raises(PacoError, match="unknown variant 'pacoo'"):
        apply_overrides(preset("smoke"), {"agent.variant": "pacoo"})
