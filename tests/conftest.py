"""Shared fixtures: one real smoke training run per session, reused by read-only tests."""

from pathlib import Path

import pytest

from paco.config import preset
from paco.train import RunResult, train


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory) -> RunResult:
    """A real `--preset smoke` run (2 tasks, 400 env steps), trained once per test session."""
    run_dir: Path = tmp_path_factory.mktemp("runs") / "smoke"
    return train(preset("smoke"), run_dir, progress=False)
