"""The named presets: what each one trains, and a real run of `transfer` at smoke size."""

import csv
import json

import pytest

from paco.cli import main
from paco.config import OFFICIAL, PRESETS, flatten, to_dict, validate

SMOKE_SIZE = ["--steps", "300", "--eval-every", "300", "--eval-episodes", "1",
              "--episode-length", "50", "--set", "exploration_steps=50",
              "--set", "buffer_per_task=1000", "--set", "agent.hidden=32,32",
              "--set", "agent.batch_size=48"]


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_is_valid(name):
    assert validate(PRESETS[name]) is PRESETS[name]


def test_transfer_is_the_papers_base_set_with_fixed_goals_and_the_official_settings():
    cfg = PRESETS["transfer"]
    assert cfg.env.tasks == ("reach-v3", "door-open-v3", "drawer-open-v3")
    assert cfg.env.goals == "fixed" and "drawer-close-v3" not in cfg.env.tasks
    flat = flatten(to_dict(cfg))
    # buffer_per_task is smaller than the official 1M, but holds the whole run: the replay
    # buffer evicts nothing, so its contents and draws are those of a 1M buffer
    assert {k: flat[k] for k in OFFICIAL if k != "buffer_per_task"} == {
        k: v for k, v in OFFICIAL.items() if k != "buffer_per_task"}
    assert cfg.buffer_per_task * len(cfg.env.tasks) >= cfg.total_steps


def test_transfer_runs_at_smoke_size(tmp_path, capsys):
    run = tmp_path / "transfer"
    assert main(["train", "--preset", "transfer", *SMOKE_SIZE, "--run-dir", str(run),
                 "--no-progress", "--no-tensorboard"]) == 0
    saved = json.loads((run / "config.json").read_text())
    assert saved["tasks"] == ["reach-v3", "door-open-v3", "drawer-open-v3"]
    assert saved["config"]["env"]["goals"] == "fixed"
    assert saved["config"]["agent"]["init"] == "official"
    with open(run / "metrics.csv", newline="") as f:
        (row,) = list(csv.DictReader(f))
    assert int(row["env_steps"]) == 300
    for task in saved["tasks"]:
        assert 0 <= float(row[f"success_{task}"]) <= 1
    out = capsys.readouterr().out
    assert "door-open-v3" in out and "drawer-open-v3" in out
