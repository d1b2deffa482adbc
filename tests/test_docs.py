"""The manual: README.md stays a front page, and the mkdocs site builds with no warning, its
option tables read from the `paco` parsers."""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parent.parent
README_MAX_LINES = 300
COMMANDS = ("train", "eval", "extend", "analyze", "bench", "sweep")


def test_readme_is_a_front_page():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, (
        f"README.md has {len(lines)} lines; keep it at most {README_MAX_LINES} and move the rest to docs/")


def _docs_hooks() -> ModuleType:
    """docs/hooks.py, imported as mkdocs imports it; skips when the docs extra is missing."""
    if importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("material") is None:
        pytest.skip("the docs extra is not installed (pip install -e '.[docs]')")
    spec = importlib.util.spec_from_file_location("paco_docs_hooks", ROOT / "docs" / "hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_docs_build_strict(tmp_path):
    _docs_hooks()
    site = tmp_path / "site"
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", str(ROOT / "mkdocs.yml"),
         "--site-dir", str(site)],
        cwd=ROOT, capture_output=True, text=True, timeout=300, env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert result.returncode == 0, result.stdout + result.stderr
    for command in COMMANDS:
        page = (site / "commands" / command / "index.html").read_text(encoding="utf-8")
        assert "paco-options" not in page, f"the options placeholder of paco {command} was not replaced"
        assert "<td><code>--" in page, f"paco {command}'s page has no options table"


def test_option_tables_hold_every_option_and_default():
    hooks = _docs_hooks()
    parsers = hooks.subcommand_parsers()
    assert set(parsers) == set(COMMANDS)
    for command, parser in parsers.items():
        table = hooks.options_reference(command).splitlines()
        rows = {line.split("`")[1].split()[0].rstrip(","): line for line in table if line.startswith("| `")}
        for action in parser._actions:
            if (not action.option_strings or action.help == argparse.SUPPRESS
                    or isinstance(action, argparse._HelpAction)):
                continue
            row = rows[action.option_strings[0]]
            if not (action.default is None or isinstance(action.default, bool) or action.default == []):
                assert f"| `{action.default}` |" in row, (command, action.option_strings, row)


def test_unknown_command_placeholder_fails_the_build():
    hooks = _docs_hooks()
    from mkdocs.exceptions import PluginError

    with pytest.raises(PluginError, match="no such command"):
        hooks.on_page_markdown("<!-- paco-options: nosuch -->", None, None, None)
