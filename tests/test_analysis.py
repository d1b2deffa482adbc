"""``paco analyze`` on real checkpoints: PCA against scikit-learn, every view of --all, errors.

The module trains two tiny real runs (3 tasks and 2 tasks, one evaluation each) and shares them.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest
import torch
from PIL import Image
from sklearn.decomposition import PCA

import paco
from analysis import video
from paco.cli import main

TASKS = ["reach-v3", "push-v3", "window-open-v3"]


def tiny_run(root: Path, tasks: list[str]) -> Path:
    """A real smoke run on ``tasks``: 50 steps per task (exploration only), then one evaluation."""
    run_dir = root / f"{len(tasks)}tasks"
    steps = str(50 * len(tasks))
    rc = main(["train", "--preset", "smoke", "--tasks", ",".join(tasks), "--steps", steps,
               "--eval-every", steps, "--run-dir", str(run_dir), "--no-progress", "--seed", "3"])
    assert rc == 0
    return run_dir


@pytest.fixture(scope="module")
def three_task_run(tmp_path_factory) -> Path:
    return tiny_run(tmp_path_factory.mktemp("analysis"), TASKS)


@pytest.fixture(scope="module")
def two_task_run(tmp_path_factory) -> Path:
    return tiny_run(tmp_path_factory.mktemp("analysis"), TASKS[:2])


def analyze(capsys, *argv: str) -> tuple[int, list[str], str]:
    """Run ``paco analyze ARGV``; return the exit code, the printed lines and stderr."""
    capsys.readouterr()
    rc = main(["analyze", *argv])
    out, err = capsys.readouterr()
    return rc, out.splitlines(), err


def check_file(path: Path) -> None:
    """The file exists, is not empty, and is a valid file of the kind its suffix says."""
    data = path.read_bytes()
    assert len(data) > 100, path
    if path.suffix == ".png":
        assert data.startswith(b"\x89PNG\r\n\x1a\n"), path
        with Image.open(path) as im:
            im.verify()
    elif path.suffix == ".pdf":
        assert data.startswith(b"%PDF-") and b"%%EOF" in data[-1024:], path
    elif path.suffix == ".gif":
        assert data.startswith((b"GIF87a", b"GIF89a")), path


def one_line_error(rc: int, err: str, text: str) -> None:
    assert rc == 2
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith("paco analyze: error: ") and text in err, err


def test_pca_coordinates_equal_sklearn(three_task_run, tmp_path, capsys):
    rc, printed, _ = analyze(capsys, "--pca", "--checkpoint", str(three_task_run),
                             "--out", str(tmp_path))
    assert rc == 0
    coords = pd.read_csv(next(Path(p) for p in printed if p.endswith(".csv")))
    assert list(coords["task"]) == ["reach", "push", "window-open"]
    w = paco.load(three_task_run).composition.numpy().astype(float)
    expected = PCA(n_components=2).fit_transform(w)
    for i, column in enumerate(("pc1", "pc2")):
        got = coords[column].to_numpy()
        assert np.allclose(got, expected[:, i], atol=1e-6) or np.allclose(got, -expected[:, i],
                                                                          atol=1e-6)


def test_curves_draw_one_line_per_task_with_the_runs_values(smoke_run, tmp_path, capsys):
    from analysis.curves import per_task_figure
    from analysis.loader import load_run

    rc, printed, _ = analyze(capsys, "--curves", "--runs", str(smoke_run.run_dir),
                             "--out", str(tmp_path))
    assert rc == 0
    per_task = [Path(p) for p in printed if Path(p).name.startswith("task_curves_")]
    assert [p.suffix for p in per_task] == [".png", ".pdf"]
    for path in per_task:
        check_file(path)
    run = load_run(smoke_run.run_dir)
    metrics = pd.read_csv(smoke_run.run_dir / "metrics.csv")
    assert len(metrics) >= 2  # a curve, not a point
    fig = per_task_figure(run.setting, [run])
    (ax,) = fig.axes  # one run: one panel
    assert [line.get_label() for line in ax.lines] == ["reach", "push"]
    for line, task in zip(ax.lines, run.tasks, strict=True):
        np.testing.assert_array_equal(line.get_xdata(), metrics["env_steps"])
        np.testing.assert_allclose(line.get_ydata(), 100 * metrics[f"success_{task}"])
    plt.close(fig)


def test_all_writes_every_view_as_valid_files(three_task_run, capsys):
    rc, printed, err = analyze(capsys, "--all", "--checkpoint", str(three_task_run),
                               "--video-tasks", "reach", "--video-size", "64",
                               "--video-format", "gif")
    assert rc == 0
    paths = [Path(p) for p in printed]
    out = three_task_run / "analysis"
    assert all(p.is_relative_to(out) for p in paths), "default --out is RUN/analysis"
    names = {p.relative_to(out).as_posix() for p in paths}
    step = "step_000000000150"
    expected = {f"pca_{step}.png", f"pca_{step}.pdf", f"pca_{step}.csv",
                f"heatmap_{step}.png", f"heatmap_{step}.pdf",
                "success_table.md", "success_table.tex", "success_table.csv",
                "paper/fig8b_pca.png", "paper/fig7_heatmap.pdf", "paper/table6.md"}
    assert expected <= names
    assert sum(n.startswith("curves_") and n.endswith(".png") for n in names) == 1
    if video.problem() is None:
        assert f"video_{step}_reach.gif" in names
        with Image.open(out / f"video_{step}_reach.gif") as im:
            assert im.size == (64, 64) and im.n_frames == 51  # reset frame + 50 steps
    assert "note: skipping --continual" in err
    for path in paths:
        check_file(path)


def test_video_exits_without_a_traceback(three_task_run, tmp_path):
    """The offscreen renderer is freed before the interpreter exits, so a user's terminal
    shows no "Exception ignored" tracebacks from the GL context's finaliser."""
    if video.problem():
        pytest.skip(video.problem())
    cmd = [sys.executable, "-c", "import sys; from paco.cli import main; sys.exit(main())",
           "analyze", "--video", str(three_task_run), "--video-tasks", "reach",
           "--video-size", "64", "--video-format", "gif", "--out", str(tmp_path)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr and "Exception ignored" not in done.stderr, done.stderr
    assert (tmp_path / "video_step_000000000150_reach.gif").exists()


def test_default_checkpoint_is_the_newest_run(three_task_run, tmp_path, monkeypatch, capsys):
    # only the checkpoints, as when a run is copied without its config.json
    shutil.copytree(three_task_run / "checkpoints", tmp_path / "checkpoints" / "r1" / "checkpoints")
    monkeypatch.chdir(tmp_path)
    rc, printed, _ = analyze(capsys, "--heatmap")
    assert rc == 0
    assert printed == [f"checkpoints/r1/analysis/heatmap_step_000000000150.{s}" for s in ("png", "pdf")]


def test_runs_sharing_a_name_keep_their_own_figures(three_task_run, tmp_path, capsys):
    for name in ("a/run", "b/run", "c/other"):
        shutil.copytree(three_task_run, tmp_path / name, ignore=shutil.ignore_patterns("analysis"))
    rc, printed, _ = analyze(capsys, "--heatmap", "--out", str(tmp_path / "out"),
                             *[a for name in ("a/run", "b/run", "c/other")
                               for a in ("--checkpoint", str(tmp_path / name))])
    assert rc == 0
    pngs = sorted(Path(p).relative_to(tmp_path / "out").parent.as_posix()
                  for p in printed if p.endswith(".png"))
    assert pngs == ["a/run", "b/run", "other"]


def test_checkpoint_label_and_run_folder_survive_a_rename(three_task_run, tmp_path):
    from analysis.loader import load_checkpoints

    inside = load_checkpoints([three_task_run])[0]
    assert inside.run_dir == three_task_run and inside.env_steps == 150
    moved = tmp_path / "best.ckpt"
    shutil.copy(inside.path, moved)
    outside = load_checkpoints([moved])[0]
    assert outside.env_steps == 150 and outside.run_dir == tmp_path
    assert outside.label == f"{tmp_path.name}/best.ckpt\nat 150 env steps"


def grown_extension(base: Path, out: Path, task: str) -> list[float]:
    """``paco extend`` that must grow Φ by one group and does not train it (no search, no SAC
    after growth), so the new task's policy is Φ composed at the best old point; returns that
    point's w."""
    rc = main(["extend", "--checkpoint", str(base), "--out", str(out), "--new-task", task,
               "--search-steps", "0", "--threshold", "1", "--grow-groups", "1",
               "--grow-steps", "0", "--set", "extend.grow_init=best", "--eval-episodes", "1",
               "--no-progress"])
    assert rc == 0
    (stage,) = json.loads((out / "extension.json").read_text())["stages"]
    assert stage["decision"] == "grown"
    return stage["search"]["best"]["w"]


def test_pca_of_a_grown_run_marks_new_bases_and_compares_policies(smoke_run, tmp_path, capsys):
    from analysis.pca import composed_actor

    base, extended = smoke_run.run_dir, tmp_path / "ext"
    w_best = grown_extension(base, extended, "reach-wall-v3")
    rc, printed, _ = analyze(capsys, "--pca", "--checkpoint", str(extended),
                             "--out", str(tmp_path / "out"))
    assert rc == 0
    for path in printed:
        check_file(Path(path))
    coords = pd.read_csv(next(Path(p) for p in printed if p.endswith(".csv")))
    assert list(coords["task"]) == ["reach", "push", "reach-wall"]
    assert list(coords["grown"]) == [False, False, True]

    # In θ = Φ w, the grown task is where the old point it starts from is: its new group is
    # Φ composed at that point, and its w is one-hot on that group.
    old, new = paco.load(base), paco.load(extended)
    assert new.composition[2].tolist() == [0.0, 0.0, 1.0]
    expected = np.concatenate([composed_actor(old.agent.actor, old.composition),
                               composed_actor(old.agent.actor, torch.tensor([w_best]))])
    np.testing.assert_allclose(composed_actor(new.agent.actor, new.composition), expected,
                               rtol=0, atol=1e-6)
    want = PCA(n_components=2).fit_transform(expected)
    for i, column in enumerate(("theta_pc1", "theta_pc2")):
        got = coords[column].to_numpy()
        sign = 1.0 if got @ want[:, i] >= 0 else -1.0
        np.testing.assert_allclose(got, sign * want[:, i], rtol=0, atol=1e-5)

    from analysis.loader import load_checkpoints  # the title says which point the rows are
    label = load_checkpoints([extended])[0].label.splitlines()
    assert label[0] == "ext" and label[-1] == "new tasks at their stage's best evaluated point"
    assert "new tasks" not in load_checkpoints([base])[0].label


def test_curve_titles_claim_a_mean_only_over_several_seeds():
    from analysis.curves import _over_seeds

    assert _over_seeds({("paco", 3): ["s0"], ("mtsac", None): ["s0"]}, " (mean over {})") == ""
    assert _over_seeds({("paco", 3): ["s0", "s1", "s2"]}, " (mean over {})") == " (mean over 3 seeds)"
    assert _over_seeds({("paco", 3): ["s0", "s1"], ("mtsac", None): ["s0"]}, "{}") == "1-2 seeds"


def test_pca_needs_three_tasks(two_task_run, capsys):
    rc, _, err = analyze(capsys, "--pca", "--heatmap", "--checkpoint", str(two_task_run))
    one_line_error(rc, err, "PCA needs at least 3 tasks")
    assert not (two_task_run / "analysis").exists(), "nothing is written before the check"


@pytest.fixture
def no_bases(tmp_path, monkeypatch):
    """An empty working folder, and a paco installed without its shipped bases (a wheel)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("paco.bases.SHIPPED_ROOT", tmp_path / "no-shipped-bases")


def test_no_checkpoint_anywhere(no_bases, capsys):
    rc, _, err = analyze(capsys, "--heatmap")
    one_line_error(rc, err, "no checkpoints under checkpoints/")


def test_video_without_renderer_says_what_to_install(three_task_run, monkeypatch, capsys):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setattr(video.ctypes.util, "find_library", lambda name: None)
    rc, _, err = analyze(capsys, "--video", str(three_task_run))
    one_line_error(rc, err, "apt-get install libosmesa6")


def test_video_unknown_task(three_task_run, capsys):
    if video.problem():
        pytest.skip(video.problem())
    rc, _, err = analyze(capsys, "--video", str(three_task_run), "--video-tasks", "door-open")
    one_line_error(rc, err, "door-open is not a task of")


def test_cli_module_is_cheap_to_import():
    code = ("import sys, paco.commands.analyze; "
            "print([m for m in ('matplotlib', 'pandas', 'sklearn', 'torch') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("view", ["--tables", "--video", "--pca"])
def test_all_with_a_named_view_and_no_checkpoint_is_an_error(no_bases, capsys, view):
    """Under --all, views without inputs are skipped with a note; a named one is an error."""
    rc, printed, err = analyze(capsys, "--all", view)
    expected = video.problem() if view == "--video" and video.problem() else "no checkpoints under"
    *notes, last = err.strip().splitlines()
    assert rc == 2 and printed == [] and "Traceback" not in err
    assert last.startswith("paco analyze: error:") and expected in last
    assert all(line.startswith("note: skipping --") for line in notes)


def test_all_alone_without_inputs_writes_only_the_papers_views(no_bases, capsys):
    rc, printed, err = analyze(capsys, "--all")
    assert rc == 0
    assert printed and all(p.startswith("paco-paper/") for p in printed)
    for view in ("pca", "heatmap", "tables", "curves"):
        assert f"note: skipping --{view}: no checkpoints" in err
