"""Training curves: TensorBoard event files read back by TensorBoard's own reader, resumes that
continue them, W&B offline, and the faults a logger meets (real runs, no mocks)."""

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import fields, replace
from pathlib import Path

import pytest
from tensorboard.backend.event_processing import plugin_event_accumulator
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from paco.checkpoint import run_checkpoints
from paco.cli import main
from paco.config import LogConfig, field_docs, preset
from paco.train import train

TASKS = ("reach-v3", "push-v3")
EVERYTHING = {"scalars": 0, "images": 0, "histograms": 0}  # keep every event, not a sample


def curves(folder: Path) -> EventAccumulator:
    """Every event in ``folder``, as TensorBoard reads it (purged steps already dropped)."""
    events = EventAccumulator(str(folder), size_guidance=EVERYTHING)
    events.Reload()
    return events


def steps(events: EventAccumulator, tag: str) -> list[int]:
    return [e.step for e in events.Scalars(tag)]


def one_line_error(capsys, argv: list[str], *expected: str) -> None:
    """Exit 2 with the error on one line, after at most the line saying what is resumed."""
    assert main(argv) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    *before, last = err
    assert last.startswith("paco train: error: ") and "Traceback" not in "".join(err), err
    assert all(line.startswith("resuming ") for line in before), err
    for text in expected:
        assert text in last, err


def test_smoke_run_logs_every_curve_tensorboard_reads_back(smoke_run):
    run = smoke_run.run_dir
    events = curves(run / "tb")
    tags = set(events.Tags()["scalars"])
    per_task = ("critic_loss", "actor_loss", "alpha", "entropy", "q_mean", "extreme", "w_reset")
    for task in TASKS:
        for name in per_task:
            # smoke: a point every 50 env steps (2 tasks); updates start after 50 per task
            assert steps(events, f"{name}/{task}") == list(range(100, 401, 50)), name
        assert steps(events, f"success/{task}") == steps(events, f"return/{task}") == [200, 400]
        assert [e.step for e in events.Histograms(f"w/{task}")] == [200, 400]
    assert steps(events, "perf/env_steps_per_s") == list(range(50, 401, 50))
    assert steps(events, "perf/update_ms") == list(range(100, 401, 50))
    assert steps(events, "success/mean") == [200, 400]
    assert {f"success/{t}" for t in TASKS} | {"return/mean"} <= tags
    # the curves agree with metrics.csv, which averages over the evaluation's interval
    final = {e.step: e.value for e in events.Scalars("success/mean")}
    assert final[400] == pytest.approx(float(smoke_run.success.mean()))
    alpha = [e.value for e in events.Scalars("alpha/reach-v3")]
    assert all(0 < a <= 1.5 for a in alpha)
    images = events.Images("W")
    assert [i.step for i in images] == [200, 400]
    assert images[0].encoded_image_string.startswith(b"\x89PNG") and images[0].width > 100
    saved = json.loads((run / "config.json").read_text())["config"]["log"]
    assert saved == {"every": 50, "tensorboard": True, "wandb": False, "wandb_project": "paco",
                     "wandb_group": ""}


def test_resume_continues_the_curves_with_no_step_twice_or_missing(tmp_path):
    """A run that logged past its newest checkpoint (here: the later checkpoints are gone, as
    if it was killed after logging them) resumes, and TensorBoard shows each step once."""
    cfg = replace(preset("smoke"), total_steps=800)
    run = tmp_path / "run"
    train(cfg, run, progress=False)
    for later in run_checkpoints(run)[-2:]:  # 600 and 800: resume from 400
        later.unlink()
    train(cfg, run, resume=True, progress=False)
    events = curves(run / "tb")
    assert steps(events, "perf/env_steps_per_s") == list(range(50, 801, 50))
    # the checkpoint holds no buffer: the resume refills it for 50 steps per task (400 to 500)
    # before updating again, so the update statistics have no point in between
    assert steps(events, "critic_loss/push-v3") == [*range(100, 401, 50), *range(500, 801, 50)]
    assert steps(events, "success/mean") == [200, 400, 600, 800]
    assert [i.step for i in events.Images("W")] == [200, 400, 600, 800]
    for tag in events.Tags()["scalars"]:
        s = steps(events, tag)
        assert s == sorted(set(s)), tag
    # so does the reader of `tensorboard --load_fast=false`, which takes a run's first
    # session start for no restart
    legacy = plugin_event_accumulator.EventAccumulator(str(run / "tb"), size_guidance={"tensors": 0})
    legacy.Reload()
    assert [e.step for e in legacy.Tensors("perf/env_steps_per_s")] == list(range(50, 801, 50))


def test_help_lists_and_documents_every_log_key(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    docs = {name: doc for name, _, _, doc in field_docs() if name.startswith("log.")}
    assert set(docs) == {f"log.{f.name}" for f in fields(LogConfig)}
    for name, doc in docs.items():
        assert name in out and doc, name
    assert "RUN/tb/" in out and "--wandb" in out


def test_no_tensorboard_writes_no_tb_folder(tmp_path):
    run = tmp_path / "run"
    assert main(["train", "--preset", "smoke", "--steps", "100", "--no-tensorboard",
                 "--run-dir", str(run), "--no-progress"]) == 0
    assert run_checkpoints(run) and not (run / "tb").exists()
    assert json.loads((run / "config.json").read_text())["config"]["log"]["tensorboard"] is False


def test_unwritable_log_folder_is_a_one_line_error_before_training(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--preset", "smoke", "--steps", "100", "--run-dir", str(run),
                 "--no-progress"]) == 0
    shutil.rmtree(run / "tb")
    (run / "tb").write_text("a file where the event files would go")
    capsys.readouterr()
    one_line_error(capsys, ["train", "--resume", str(run), "--steps", "200", "--no-progress"],
                   f"cannot write TensorBoard logs to {run / 'tb'}", "--no-tensorboard")
    assert [p.name for p in run_checkpoints(run)] == ["step_000000000100.ckpt"]
    # a logging option may change on resume: what is logged changes no result
    assert main(["train", "--resume", str(run), "--steps", "200", "--no-tensorboard",
                 "--log-every", "20", "--no-progress"]) == 0
    assert json.loads((run / "config.json").read_text())["config"]["log"]["every"] == 20


def test_old_run_without_log_settings_resumes_with_tensorboard_on(tmp_path):
    run = tmp_path / "run"
    assert main(["train", "--preset", "smoke", "--steps", "100", "--no-tensorboard",
                 "--run-dir", str(run), "--no-progress"]) == 0
    record = json.loads((run / "config.json").read_text())
    del record["config"]["log"]  # as paco wrote it before the training curves
    (run / "config.json").write_text(json.dumps(record))
    assert main(["train", "--resume", str(run), "--steps", "200", "--no-progress"]) == 0
    saved = json.loads((run / "config.json").read_text())["config"]["log"]
    assert saved["tensorboard"] is True and saved["every"] == 5000  # the defaults
    assert steps(curves(run / "tb"), "success/mean") == [200]


def test_a_full_disk_turns_logging_off_and_the_run_goes_on(tmp_path, capsys):
    """The event file is swapped for a link to /dev/full as soon as it exists: every later
    write of the TensorBoard writer fails with ENOSPC, as on a full disk."""
    if not os.access("/dev/full", os.W_OK):
        pytest.skip("no /dev/full to write to")
    run = tmp_path / "run"
    done = threading.Event()

    def fill_the_disk() -> None:
        while not done.is_set():
            found = list((run / "tb").glob("events.out.tfevents.*"))
            if found:
                link = run / "tb" / "full"
                link.symlink_to("/dev/full")
                link.replace(found[0])
                return
            time.sleep(0.001)

    filler = threading.Thread(target=fill_the_disk)
    filler.start()
    try:
        result = train(preset("smoke"), run, progress=False)
    finally:
        done.set()
        filler.join()
    assert (run / "tb").is_dir() and os.path.realpath(next((run / "tb").iterdir())) == "/dev/full"
    assert result.env_steps == 400
    assert [p.name for p in run_checkpoints(run)][-1] == "step_000000000400.ckpt"
    assert len((run / "metrics.csv").read_text().splitlines()) == 3  # header, 200, 400
    err = capsys.readouterr().err
    assert err.count("cannot write the training curves") == 1, err
    assert "No space left on device" in err and "Traceback" not in err


def test_extend_logs_each_stage_in_its_output_folder(smoke_run, tmp_path):
    out = tmp_path / "ext"
    assert main(["extend", "--checkpoint", str(smoke_run.run_dir), "--out", str(out),
                 "--no-progress", "--new-task", "reach-wall-v3", "--search-steps", "60",
                 "--eval-every", "30", "--grow-steps", "60", "--threshold", "1"]) == 0
    stage = json.loads((out / "extension.json").read_text())["stages"][0]
    assert stage["decision"] == "grown"
    events = curves(out / "tb")
    # env steps go on from the base checkpoint's 400
    assert steps(events, "search_success/reach-wall-v3") == [400, 430, 460]
    assert steps(events, "search_return/reach-wall-v3") == [400, 430, 460]
    assert steps(events, "growth_success/reach-wall-v3") == [460, 490, 520]
    assert steps(events, "success/reach-v3") == steps(events, "success/push-v3") == [400, 520]
    assert steps(events, "success/reach-wall-v3") == [520]
    assert [e.value for e in events.Scalars("groups/K")] == [2, 3]
    growth = [e.value for e in events.Scalars("growth_success/reach-wall-v3")]
    assert growth == [p["success"] for p in stage["growth"]["curve"]]


def test_wandb_offline_writes_its_run_files(tmp_path):
    pytest.importorskip("wandb")
    run = tmp_path / "run"
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_DIR": str(tmp_path / "wandb-dir"),
           "WANDB_SILENT": "true"}
    (tmp_path / "wandb-dir").mkdir()
    done = subprocess.run([sys.executable, "-m", "paco.cli", "train", "--preset", "smoke",
                           "--wandb", "--wandb-project", "paco-test", "--run-dir", str(run),
                           "--no-progress"], capture_output=True, text=True, timeout=300,
                          env=env)
    assert done.returncode == 0, done.stderr
    record = json.loads((run / "config.json").read_text())
    run_id = record["wandb_run_id"]
    assert record["config"]["log"]["wandb"] is True
    offline = list((tmp_path / "wandb-dir" / "wandb").glob(f"offline-run-*-{run_id}"))
    assert len(offline) == 1, list((tmp_path / "wandb-dir").rglob("*"))
    # the run's records, as `wandb sync` will upload them: the curves' tags and the config
    records = (offline[0] / f"run-{run_id}.wandb").read_bytes()
    for tag in ("critic_loss/reach-v3", "entropy/push-v3", "q_mean/reach-v3", "success/mean",
                "return/push-v3", "w/reach-v3", "perf/update_ms", "wandb_project"):
        assert tag.encode() in records, tag
    images = sorted(p.name.split("_")[1] for p in (offline[0] / "files" / "media" / "images").iterdir())
    assert images == ["200", "400"]  # W at each evaluation
    assert (run / "tb").is_dir()  # TensorBoard as well


def test_wandb_without_the_package_says_how_to_install_it(tmp_path):
    argv = ["train", "--preset", "smoke", "--wandb", "--run-dir", str(tmp_path / "r")]
    code = ("import sys; sys.modules['wandb'] = None; from paco.cli import main; "  # not installed
            f"sys.exit(main({argv!r}))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    err = done.stderr.strip().splitlines()
    assert len(err) == 1 and "pip install -e '.[wandb]'" in err[0], done.stderr
    assert not (tmp_path / "r").exists()


def test_wandb_that_cannot_start_is_a_one_line_error_and_leaves_no_run_folder(tmp_path):
    pytest.importorskip("wandb")
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    env |= {"HOME": str(tmp_path), "WANDB_DIR": str(tmp_path)}  # no API key anywhere
    run = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "paco.cli", "train", "--preset", "smoke",
                           "--wandb", "--run-dir", str(run), "--no-progress"],
                          capture_output=True, text=True, timeout=300, env=env,
                          stdin=subprocess.DEVNULL)
    assert done.returncode == 2, done.stderr
    err = done.stderr.strip().splitlines()[-1]
    assert err.startswith("paco train: error: cannot start W&B: ") and "WANDB_MODE=offline" in err
    assert not run.exists()  # so the same command runs again once W&B can start


def test_sweep_passes_logging_options_and_groups_wandb_by_sweep(tmp_path):
    pytest.importorskip("wandb")
    out = tmp_path / "my-sweep"
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_DIR": str(tmp_path),
           "WANDB_SILENT": "true"}
    done = subprocess.run([sys.executable, "-m", "paco.cli", "sweep", "--no-progress",
                           "--local-serial", "--preset", "smoke", "--steps", "100",
                           "--no-tensorboard", "--wandb", "--out", str(out)],
                          capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stdout + done.stderr
    (trial,) = [p for p in out.iterdir() if (p / "config.json").exists()]
    log = json.loads((trial / "config.json").read_text())["config"]["log"]
    assert log["wandb"] is True and log["wandb_group"] == "my-sweep"
    assert log["tensorboard"] is False and not (trial / "tb").exists()
