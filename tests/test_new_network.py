"""Adding a network is one entry in `paco.nn.NETWORKS`: this file does only that (the manual's
recipe, docs/adding-a-network.md), and the network then trains, checkpoints, loads in
``paco eval`` and acts in torch."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import paco
from paco.cli import main
from paco.nn import NETWORKS, CompositionalMLP, NetworkSpec


class LayerNormCompositionalMLP(CompositionalMLP):
    """A compositional MLP with a layer norm after every hidden layer."""

    def forward(self, x, w):
        for i, layer in enumerate(self.layers):
            x = layer(x, w)
            if i < len(self.layers) - 1:
                x = torch.relu(F.layer_norm(x, x.shape[-1:]))
        return x


@pytest.fixture
def layernorm_network():
    NETWORKS["layernorm"] = NetworkSpec(LayerNormCompositionalMLP, learned_w=True,
                                        layers=lambda net: list(net.layers))
    yield "layernorm"
    del NETWORKS["layernorm"]


def test_a_registered_network_trains_checkpoints_and_loads_in_eval(layernorm_network, tmp_path,
                                                                   capsys):
    run = tmp_path / "run"
    assert main(["train", "--preset", "smoke", "--steps", "150", "--set",
                 f"agent.network={layernorm_network}", "--run-dir", str(run),
                 "--no-progress", "--no-tensorboard"]) == 0
    policy = paco.load(run)
    assert isinstance(policy.agent.actor.net, LayerNormCompositionalMLP)
    assert policy.agent.composition.requires_grad and policy.num_groups == 2
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no NumPy forward: torch acts, without a warning
        assert not policy.agent.numpy_actor.matches_torch()
        obs = np.random.default_rng(0).normal(size=(2, 39)).astype(np.float32)
        actions = policy.agent.explore(obs, np.random.default_rng(1))
    expected = policy.agent._explore_in_torch(obs, np.random.default_rng(1))
    np.testing.assert_array_equal(actions, expected)
    saved = json.loads((run / "config.json").read_text())
    assert saved["config"]["agent"]["network"] == layernorm_network

    capsys.readouterr()
    assert main(["eval", "--checkpoint", str(run), "--episodes", "1", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["success"]) == {"reach-v3", "push-v3"}


def test_an_unregistered_network_name_is_one_line(capsys):
    assert main(["train", "--preset", "smoke", "--set", "agent.network=layernorm",
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "agent.network must be one of compositional, onehot" in err
    assert "Traceback" not in err
