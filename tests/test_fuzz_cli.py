"""Property-based: bad arguments to any command give one line on stderr and exit 2."""

import contextlib
import io
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from paco.cli import main

FUZZ = settings(max_examples=25, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])

names = st.text(alphabet="abcdefghijklmnopqrstuvwxyz-0123456789", min_size=1, max_size=20)
negative = st.integers(max_value=0).map(str)
absurd = st.integers(min_value=10**13, max_value=10**30).map(str)
not_a_number = st.sampled_from(["ten", "1.5.2", "", "nan", "--", "0x"])


def run(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as e:  # argparse's own errors
            code = e.code
    return code, err.getvalue()


def assert_clean_failure(code: int, err: str, root: Path) -> None:
    lines = [line for line in err.strip().splitlines() if not line.startswith("note:")]
    assert code == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert not list(root.rglob("*.tmp")), "a half-written file was left behind"


@FUZZ
@given(
    flag=st.sampled_from(["--steps", "--eval-every", "--eval-episodes", "--episode-length",
                          "--seed", "--log-every"]),
    value=st.one_of(negative, absurd, not_a_number),
)
def test_train_rejects_bad_numbers(tmp_path, flag, value):
    assume(not (flag == "--seed" and value == "0"))  # seed 0 is a good number
    run_dir = Path(tempfile.mkdtemp(dir=tmp_path)) / "run"
    code, err = run(["train", flag, value, "--run-dir", str(run_dir), "--no-progress"])
    assert_clean_failure(code, err, tmp_path)
    assert not run_dir.exists()


@FUZZ
@given(task=names.filter(lambda s: not s.endswith(("-v3", "-v2"))))
def test_train_rejects_unknown_tasks(tmp_path, task):
    code, err = run(["train", f"--tasks={task}", "--run-dir", str(tmp_path / "r"), "--no-progress"])
    assert_clean_failure(code, err, tmp_path)
    assert "unknown task" in err


@FUZZ
@given(key=names, value=names)
def test_train_rejects_unknown_or_bad_set(tmp_path, key, value):
    code, err = run(["train", "--set", f"agent.{key}x={value}", "--run-dir", str(tmp_path / "r")])
    assert_clean_failure(code, err, tmp_path)


@FUZZ
@given(where=st.sampled_from(["missing", "dir", "garbage", "empty"]), episodes=st.integers(-5, 3))
def test_eval_rejects_bad_checkpoints(tmp_path, where, episodes):
    target = Path(tempfile.mkdtemp(dir=tmp_path)) / "thing"
    if where == "dir":
        target.mkdir(exist_ok=True)
    elif where == "garbage":
        target.write_bytes(b"\x80\x04garbage")
    elif where == "empty":
        target.write_bytes(b"")
    code, err = run(["eval", "--checkpoint", str(target), "--episodes", str(episodes)])
    assert_clean_failure(code, err, tmp_path)


def test_unwritable_run_dir(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("I am a file")
    code, err = run(["train", "--preset", "smoke", "--run-dir", str(blocker / "run")])
    assert_clean_failure(code, err, tmp_path)
    assert "cannot create run folder" in err
    assert blocker.read_text() == "I am a file"


outside_unit = st.one_of(st.floats(max_value=-1e-6, allow_nan=False),
                         st.floats(min_value=1.000001, allow_infinity=False))


@FUZZ
@given(threshold=outside_unit, missing=names)
def test_extend_rejects_bad_threshold_and_missing_checkpoints(tmp_path, threshold, missing):
    ckpt = str(tmp_path / f"no-{missing}")
    code, err = run(["extend", "--checkpoint", ckpt, "--new-task", "drawer-close-v2",
                     "--threshold", repr(threshold), "--out", str(tmp_path / "out")])
    assert_clean_failure(code, err, tmp_path)
    assert not (tmp_path / "out").exists()


@FUZZ
@given(missing=names, view=st.sampled_from(["--pca", "--heatmap", "--video"]))
def test_analyze_rejects_missing_inputs(tmp_path, missing, view):
    target = str(tmp_path / f"no-{missing}")
    argv = ["analyze", view, target] if view == "--video" else ["analyze", view, "--checkpoint", target]
    code, err = run([*argv, "--out", str(tmp_path / "out")])
    assert_clean_failure(code, err, tmp_path)


@FUZZ
@given(repeats=negative)
def test_bench_rejects_bad_numbers(tmp_path, repeats):
    code, err = run(["bench", "--size", "tiny", "--repeats", repeats])
    assert_clean_failure(code, err, tmp_path)


@FUZZ
@given(seeds=st.sampled_from(["a-b", "5-2", "-3", "1,,x", "0-", "x"]),
       junk=st.text(alphabet="xyz,-", min_size=1, max_size=5).filter(lambda s: "x" in s or "y" in s
                                                                    or "z" in s))
def test_sweep_rejects_bad_seed_specs(tmp_path, seeds, junk):
    code, err = run(["sweep", "--local-serial", "--preset", "smoke", "--seeds", f"{seeds}{junk}",
                     "--out", str(tmp_path / "sweep")])
    assert_clean_failure(code, err, tmp_path)
