"""Committed records name paths relative to the repository, never one machine's absolute path:
a record that says ``/work/main/checkpoints/...`` or ``--out /tmp/x`` reads wrong on every other
clone (`paco.provenance.portable_path` is how paco writes them)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
RECORD_FOLDERS = ("results", "checkpoints", "docs")

# A path starts where no path or word character comes before it, so that a relative path
# (``results/tmp/x``) or a URL's host and path (``https://host/home/x``) is not one.
POSIX_MACHINE_PATH = re.compile(r"(?<![\w.~/-])/(?:work|tmp|root|home|Users)/[^\s\"'`),\]]*")
WINDOWS_DRIVE_PATH = re.compile(r"(?<![\w])[A-Za-z]:[\\/]+[\w.-][^\s\"'`),\]]*")


def machine_paths(text: str) -> list[tuple[int, str]]:
    """Each absolute machine path in ``text``, with its 1-based line number."""
    return [(number, match.group(0))
            for number, line in enumerate(text.splitlines(), start=1)
            for pattern in (POSIX_MACHINE_PATH, WINDOWS_DRIVE_PATH)
            for match in pattern.finditer(line)]


def text_of(file: Path) -> str | None:
    """A file's text, or None for a binary one (a NUL byte, as git judges, or not UTF-8)."""
    data = file.read_bytes()
    if b"\0" in data[:8000]:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def offending_lines(root: Path, names: list[str]) -> list[str]:
    """``file:line: path`` for every absolute machine path in the text files ``names`` under ``root``."""
    found = []
    for name in names:
        text = text_of(root / name)
        if text is not None:
            found += [f"{name}:{number}: {path}" for number, path in machine_paths(text)]
    return found


def tracked_records() -> list[str]:
    """The git-tracked files under the record folders that exist in this checkout."""
    try:
        listing = subprocess.run(["git", "ls-files", "-z", "--", *RECORD_FOLDERS], cwd=REPO,
                                 capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: no list of tracked records")
    names = [name for name in listing.decode().split("\0") if name]
    return [name for name in names if (REPO / name).is_file()]


def test_tracked_records_name_no_absolute_machine_path():
    names = tracked_records()
    assert any(name.endswith(".json") for name in names), "found no tracked records to check"
    offenders = offending_lines(REPO, names)
    assert not offenders, "records holding an absolute machine path (name it relative to the " \
        "repository root):\n" + "\n".join(offenders)


def test_check_names_the_file_and_line_of_an_absolute_path(tmp_path):
    (tmp_path / "extension.json").write_text(
        '{\n  "base_checkpoint": "checkpoints/quick/checkpoints/step_000000300000.ckpt",\n'
        '  "extended_from": "/work/main/checkpoints/quick/checkpoints/step_000000300000.ckpt"\n}\n')
    (tmp_path / "README.md").write_text(
        "see https://example.org/home/page and results/tmp/notes\n"
        "python study.py --out /tmp/keep-s0  # then\n"
        "on Windows: `C:\\Users\\me\\paco\\checkpoints`\n"
        "timestamps like 20:25:36 and ratios like 1:2 are no paths\n")
    (tmp_path / "payload.ckpt").write_bytes(b"PK\0\0/work/main/x")

    assert offending_lines(tmp_path, ["extension.json", "README.md", "payload.ckpt"]) == [
        "extension.json:3: /work/main/checkpoints/quick/checkpoints/step_000000300000.ckpt",
        "README.md:2: /tmp/keep-s0",
        "README.md:3: C:\\Users\\me\\paco\\checkpoints",
    ]


def test_check_catches_each_kind_of_machine_path():
    for path in ("/home/ann/x", "/root/.cache/y", "/Users/ann/z", "/tmp/w", "D:/data/runs"):
        assert machine_paths(f"run: {path}") == [(1, path)], path
