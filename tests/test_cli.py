"""The paco command as a user runs it: one-line errors with exit 2, eval output, presets."""

import json

import pytest

from paco.checkpoint import run_checkpoints
from paco.cli import main, train_config_from_args
from paco.config import PRESETS, apply_overrides, load_toml, parse_set, preset
from paco.envs import resolve_task
from paco.errors import PacoError


def run_cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code, err, *needles):
    assert code == 2
    lines = [line for line in err.strip().splitlines() if not line.startswith("note:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0]


def test_v2_alias_with_notice(capsys):
    assert resolve_task("drawer-close-v2") == "drawer-close-v3"
    assert "drawer-close-v3" in capsys.readouterr().err
    assert resolve_task("reach-v3") == "reach-v3"
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(
    ("argv", "needles"),
    [
        (["train", "--tasks", "drawer-clse-v3"], ["unknown task", "drawer-close-v3"]),
        (["train", "--tasks", "reach-v3,reach-v2"], ["twice"]),
        (["train", "--steps", "-5"], ["total_steps"]),
        (["train", "--eval-episodes", "0"], ["eval_episodes"]),
        (["train", "--set", "agent.num_groups=abc"], ["agent.num_groups", "int"]),
        (["train", "--set", "agent.nope=1"], ["unknown config key"]),
        (["train", "--set", "novalue"], ["key=value"]),
        (["train", "--preset", "huge"], ["unknown preset", "quick"]),
        (["train", "--config", "/nonexistent.toml"], ["not found"]),
        (["train", "--resume", "/nonexistent-run"], ["not a paco run folder"]),
        (["train", "--inject-fault", "reach-v3", "--preset", "smoke"], ["TASK@STEP:SCALE"]),
        (["eval", "--checkpoint", "/nonexistent.ckpt"], ["not found"]),
    ],
)
def test_bad_input_gives_one_line_and_exit_2(capsys, argv, needles):
    code, _, err = run_cli(capsys, *argv)
    assert_one_line_error(code, err, *needles)


@pytest.mark.parametrize("argv", [["train", "--variant", "bogus"], ["train", "--steps", "ten"],
                                  ["nosuchcommand"]])
def test_argparse_errors_exit_2(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_corrupted_checkpoint_is_named(capsys, tmp_path, smoke_run):
    good = run_checkpoints(smoke_run.run_dir)[-1]
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(good.read_bytes()[:-100])
    code, _, err = run_cli(capsys, "eval", "--checkpoint", str(bad))
    assert_one_line_error(code, err, str(bad), "corrupted")
    (tmp_path / "junk.ckpt").write_text("hello")
    code, _, err = run_cli(capsys, "eval", "--checkpoint", str(tmp_path / "junk.ckpt"))
    assert_one_line_error(code, err, "not a paco checkpoint")
    code, _, err = run_cli(capsys, "eval", "--checkpoint", str(tmp_path))
    assert_one_line_error(code, err, "no paco run")


def test_existing_run_dir_is_not_overwritten(capsys, smoke_run):
    before = sorted(p.name for p in run_checkpoints(smoke_run.run_dir))
    code, _, err = run_cli(capsys, "train", "--preset", "smoke", "--run-dir", str(smoke_run.run_dir))
    assert_one_line_error(code, err, "already exists", "--resume", "--overwrite")
    assert sorted(p.name for p in run_checkpoints(smoke_run.run_dir)) == before


def test_eval_prints_table_and_json(capsys, smoke_run):
    code, out, _ = run_cli(capsys, "eval", "--checkpoint", str(smoke_run.run_dir), "--episodes", "1")
    assert code == 0 and "reach-v3" in out and "mean" in out
    code, out, _ = run_cli(capsys, "eval", "--checkpoint", str(smoke_run.run_dir), "--episodes",
                           "1", "--json")
    data = json.loads(out)
    assert code == 0 and set(data["success"]) == {"reach-v3", "push-v3"}
    assert data["mean_success"] == pytest.approx(sum(data["success"].values()) / 2)


def test_paper_preset_matches_tables_7_and_8():
    p = PRESETS["paper"]
    assert p.agent.num_groups == 5 and p.agent.hidden == (400, 400, 400)
    assert p.agent.batch_size == 1280 and p.agent.extreme_loss_threshold == 3e3
    assert p.agent.composition_lr == p.agent.actor_lr == p.agent.critic_lr == 3e-4
    assert p.agent.gamma == 0.99 and p.agent.tau == 0.005
    assert p.env.benchmark == "mt10" and p.env.goals == "random" and p.env.episode_length == 150
    assert p.total_steps == 20_000_000 and p.exploration_steps == 1500
    assert p.buffer_size == 1_000_000


def test_precedence_preset_toml_set_flags(tmp_path):
    from paco.cli import build_parser

    toml = tmp_path / "c.toml"
    toml.write_text('seed = 3\n[agent]\nnum_groups = 7\nhidden = [64, 64]\n[env]\ngoals = "fixed"\n')
    args = build_parser().parse_args(
        ["train", "--preset", "quick", "--config", str(toml), "--set", "agent.num_groups=4",
         "--set", "seed=5", "--seed", "9", "--tasks", "reach-v2,push-v3"])
    cfg = train_config_from_args(args)
    assert cfg.agent.num_groups == 4 and cfg.agent.hidden == (64, 64)
    assert cfg.seed == 9 and cfg.env.goals == "fixed"
    assert cfg.env.tasks == ("reach-v3", "push-v3")
    assert cfg.agent.batch_size == preset("quick").agent.batch_size


def test_overrides_parse_types(tmp_path):
    cfg = apply_overrides(preset("smoke"), parse_set(["agent.hidden=[8,9]", "save_buffer=true",
                                                     "total_steps=1e4", "agent.tau=0.01"]))
    assert cfg.agent.hidden == (8, 9) and cfg.save_buffer is True
    assert cfg.total_steps == 10_000 and cfg.agent.tau == 0.01
    with pytest.raises(PacoError, match="section"):
        apply_overrides(cfg, {"agent": "x"})
    bad = tmp_path / "bad.toml"
    bad.write_text("[agent]\nnum_groups = = 3\n")
    with pytest.raises(PacoError, match="not valid TOML"):
        load_toml(bad)


def test_help_documents_presets_and_keys(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    for needle in ("paper", "quick", "smoke", "agent.num_groups", "env.goals", "--resume"):
        assert needle in out
