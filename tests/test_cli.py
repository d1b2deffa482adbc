"""The paco command as a user runs it: one-line errors with exit 2, eval output, presets."""

import csv
import json

import pytest

from paco.checkpoint import run_checkpoints
from paco.cli import main
from paco.commands.train import train_config_from_args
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


COUNT_OPTIONS = [
    (["train"], "--steps"), (["train"], "--eval-every"), (["train"], "--seed"),
    (["extend", "--new-task", "reach-v3"], "--search-steps"),
    (["extend", "--new-task", "reach-v3"], "--grow-groups"),
    (["eval"], "--episodes"), (["analyze"], "--video-size"), (["bench"], "--repeats"),
    (["sweep"], "--max-retries"), (["sweep"], "--steps"),
    (["train"], "--log-every"), (["sweep"], "--log-every"),
]


@pytest.mark.parametrize(("command", "flag"), COUNT_OPTIONS)
def test_counts_take_e_notation_and_refuse_fractions(capsys, command, flag):
    from paco.cli import build_parser

    dest = flag.lstrip("-").replace("-", "_")
    for text, value in (("1e3", 1000), ("2e7", 20_000_000), ("1e12", 10**12), ("7", 7)):
        got = getattr(build_parser().parse_args([*command, flag, text]), dest)
        assert type(got) is int and got == value
    for text in ("1.5e0", "1e-3", "nan", "inf"):
        with pytest.raises(SystemExit) as exc:
            main([*command, flag, text])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"argument {flag}: " in err[0] and repr(text) in err[0], err


def test_count_is_exact_and_shared_by_set_and_fault_specs():
    from paco.commands.train import parse_fault
    from paco.counts import count

    assert count("12345678901234567890123") == 12345678901234567890123  # beyond float's 2**53
    assert count("1.2345678901234567e16") == 12345678901234567
    assert count(1e3) == 1000 and count(" 1_000 ") == 1000 and count("-5") == -5
    assert apply_overrides(preset("smoke"), parse_set(["total_steps=2e7"])).total_steps == 20_000_000
    for bad in ("total_steps=1.5e0", "total_steps=inf", "seed=1e-3"):
        with pytest.raises(PacoError, match="is not of type int"):
            apply_overrides(preset("smoke"), parse_set([bad]))
    assert parse_fault("reach-v3@1e2:0.5", ["reach-v3"]).at_step == 100
    with pytest.raises(PacoError, match="TASK@STEP:SCALE"):
        parse_fault("reach-v3@2.5e0:0.5", ["reach-v3"])


def test_help_documents_presets_and_keys(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    for needle in ("paper", "quick", "smoke", "agent.num_groups", "env.goals", "--resume"):
        assert needle in out


def _copy_run(smoke_run, tmp_path):
    import shutil

    return shutil.copytree(smoke_run.run_dir, tmp_path / "run")


def test_resuming_a_finished_run_reports_its_final_evaluation(capsys, tmp_path, smoke_run):
    run = _copy_run(smoke_run, tmp_path)
    config_before = (run / "config.json").read_text()
    code, out, err = run_cli(capsys, "train", "--resume", str(run), "--no-progress")
    assert code == 0 and "already finished at 400 env steps" in err
    with open(run / "metrics.csv", newline="") as f:
        last = list(csv.DictReader(f))[-1]
    for task in ("reach-v3", "push-v3"):
        assert f"{task} {float(last[f'success_{task}']):.2f}" in " ".join(out.split())
    assert "nan" not in out
    assert (run / "config.json").read_text() == config_before
    code, _, err = run_cli(capsys, "train", "--resume", str(run), "--steps", "200")
    assert_one_line_error(code, err, "--steps 200 is not above the 400 env steps")
    assert (run / "config.json").read_text() == config_before


@pytest.mark.parametrize(("extra", "needles"), [
    (["--seed", "5", "--variant", "mtsac"], ["keeps its config", "seed (the run has 0)",
                                             "agent.network (the run has 'compositional')",
                                             "agent.extreme_loss (the run has 'mask_reset')"]),
    (["--set", "total_steps=800"], ["total_steps (the run has 400)"]),
    (["--preset", "quick"], ["keeps its config", "env.tasks"]),
])
def test_resume_refuses_options_that_change_the_run(capsys, tmp_path, smoke_run, extra, needles):
    run = _copy_run(smoke_run, tmp_path)
    code, _, err = run_cli(capsys, "train", "--resume", str(run), *extra)
    assert_one_line_error(code, err, *needles)


def test_resume_accepts_the_options_the_run_was_made_with(capsys, tmp_path, smoke_run):
    """What `paco sweep` does when it resumes a trial: it repeats the trial's options."""
    run = _copy_run(smoke_run, tmp_path)
    code, _, err = run_cli(capsys, "train", "--resume", str(run), "--preset", "smoke",
                           "--steps", "600", "--no-progress")
    assert code == 0 and "resuming" in err


@pytest.mark.parametrize("broken", ["{", "{}", '{"config": "x"}'])
def test_resume_with_a_broken_config_is_one_line(capsys, tmp_path, smoke_run, broken):
    run = _copy_run(smoke_run, tmp_path)
    (run / "config.json").write_text(broken)
    code, _, err = run_cli(capsys, "train", "--resume", str(run))
    assert_one_line_error(code, err, "not a readable paco run config")


def test_resume_with_broken_metrics_is_one_line(capsys, tmp_path, smoke_run):
    run = _copy_run(smoke_run, tmp_path)
    (run / "metrics.csv").write_text("env_steps,mean_success\nabc,0.5\n")
    code, _, err = run_cli(capsys, "train", "--resume", str(run), "--steps", "600",
                           "--no-progress")
    assert_one_line_error(code, err, "not a readable metrics file")


def test_a_failed_start_leaves_no_run_folder(capsys, tmp_path, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # as on a CPU machine
    run = tmp_path / "run"
    code, _, err = run_cli(capsys, "train", "--preset", "smoke", "--device", "cuda",
                           "--run-dir", str(run))
    assert_one_line_error(code, err, "torch sees no CUDA GPU")
    assert not run.exists()  # so the same command with --device cpu can run
    code, _, err = run_cli(capsys, "bench", "--size", "tiny", "--case", "layer", "--device", "tpu")
    assert_one_line_error(code, err, "--device must be auto, cpu or cuda")


def test_unusable_paths_are_one_line(capsys, tmp_path, smoke_run):
    code, _, err = run_cli(capsys, "train", "--preset", "smoke", "--config", str(tmp_path))
    assert_one_line_error(code, err, "cannot read config file")
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00junk")
    code, _, err = run_cli(capsys, "train", "--preset", "smoke", "--config", str(binary))
    assert_one_line_error(code, err, "not valid TOML")
    afile = tmp_path / "afile"
    afile.write_text("x")
    code, _, err = run_cli(capsys, "train", "--preset", "smoke", "--run-dir", str(afile))
    assert_one_line_error(code, err, "is a file, not a folder")
    code, _, err = run_cli(capsys, "analyze", "--heatmap", "--checkpoint", str(smoke_run.run_dir),
                           "--out", str(afile))
    assert_one_line_error(code, err, "is a file, not a folder")


def _craft(path, payload):
    """A checkpoint file that passes every integrity check but holds ``payload``: written by
    the format's own writer, so that only its contents are wrong."""
    from paco.checkpoint import save_checkpoint

    save_checkpoint(path, payload)
    return path


def test_crafted_checkpoints_with_a_valid_checksum_are_one_line(capsys, tmp_path, smoke_run):
    import torch

    from paco.checkpoint import read_checkpoint

    good = read_checkpoint(run_checkpoints(smoke_run.run_dir)[-1])
    weights = dict(good["agent"])
    weights["composition"] = torch.zeros(2, 7)  # K = 7 in a K = 2 config
    cases = [
        ({**good, "tasks": ["reach-v3", "fly-to-moon-v3"]}, "not Meta-World v3 tasks"),
        ({**good, "config": "x"}, "does not fit this version of paco"),
        (torch.zeros(3), "holds no paco checkpoint"),
        ({**good, "agent": weights}, "size mismatch for composition"),
    ]
    for i, (payload, needle) in enumerate(cases):
        code, _, err = run_cli(capsys, "eval", "--checkpoint", str(_craft(tmp_path / f"{i}.ckpt", payload)))
        assert_one_line_error(code, err, needle)
