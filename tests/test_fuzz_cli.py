"""Property-based: bad arguments to any command give one line on stderr and exit 2."""

import contextlib
import io
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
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
                          "--seed"]),
    value=st.one_of(negative, absurd, not_a_number),
)
def test_train_rejects_bad_numbers(tmp_path, flag, value):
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
