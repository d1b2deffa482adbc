"""Output a user can trust: every ``--help`` is plain text and explains every option, the PCA
after ``paco extend`` tells the new tasks from the base's, and the paper's Table 6 figure
draws its published points only."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib.collections import PathCollection, PolyCollection
from matplotlib.figure import Figure

from analysis import paper, pca, style
from analysis.loader import paper_results
from paco import bases
from paco.cli import COMMANDS, build_parser, main
from paco.config import PRESETS


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The parsers of ``parser``'s subcommands, by name (none if it has no subcommands)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def every_parser() -> dict[str, argparse.ArgumentParser]:
    """``paco``, each of its subcommands, ``python -m paco.bases`` and each of its."""
    found = {}
    for root in (build_parser(), bases.build_parser()):
        found[root.prog] = root
        found |= {sub.prog: sub for sub in subcommands(root).values()}
    return found


PARSERS = every_parser()


def test_every_subcommand_of_paco_is_checked():
    names = set(subcommands(build_parser()))
    assert names == set(COMMANDS)  # what `paco --help` lists, extend included
    assert {f"paco {name}" for name in names} <= set(PARSERS)
    assert {"python -m paco.bases ship", "python -m paco.bases park"} <= set(PARSERS)


def in_required_group(parser: argparse.ArgumentParser, action: argparse.Action) -> bool:
    """Whether ``action`` is one of a required set of alternatives (it has no default)."""
    return any(group.required and action in group._group_actions
               for group in parser._mutually_exclusive_groups)


@pytest.mark.parametrize("prog", sorted(PARSERS))
def test_help_is_plain_text_and_explains_every_option(prog):
    parser = PARSERS[prog]
    text = parser.format_help()
    assert "``" not in text, f"{prog} --help shows reStructuredText literals"
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction) or action.help == argparse.SUPPRESS:
            continue
        name = "/".join(action.option_strings) or action.dest
        if isinstance(action, argparse._SubParsersAction):
            assert all(choice.help for choice in action._choices_actions), prog
            continue
        assert action.help and action.help.strip(), f"{prog} {name} has no help"
        takes_value = action.option_strings and action.nargs != 0
        if takes_value and not action.required and not in_required_group(parser, action):
            assert "default" in action.help, f"{prog} {name}'s help does not say its default"


def test_train_help_states_the_paper_presets_values():
    text = " ".join(PARSERS["paco train"].format_help().split())  # unwrapped
    paper_config = PRESETS["paper"]
    assert f"(default: the preset's; paper: {paper_config.total_steps:,})" in text
    assert f"(default: the preset's; paper: {paper_config.env.episode_length})" in text
    assert "'mask_reset' masks it out" in text  # a field's docstring, its ``literal`` quoted


@pytest.fixture
def drawn(monkeypatch) -> list[tuple[str, Figure]]:
    """Every figure the views save, with its file stem's name, before it is closed."""
    figures: list[tuple[str, Figure]] = []
    save = style.save

    def keep(fig: Figure, stem: Path) -> list[Path]:
        figures.append((stem.name, fig))
        return save(fig, stem)

    monkeypatch.setattr(style, "save", keep)
    return figures


def extend(base: Path, out: Path, task: str, *grow: str) -> None:
    """``paco extend`` without training (no search or growth steps, one episode per score):
    with ``grow`` options Φ grows, else the task stays in the subspace."""
    holds = ["--threshold", "0", "--grow-groups", "0"]
    rc = main(["extend", "--checkpoint", str(base), "--out", str(out), "--new-task", task,
               "--search-steps", "0", "--grow-steps", "0", "--eval-episodes", "1",
               "--no-progress", *(grow or holds)])
    assert rc == 0


def test_pca_after_extend_marks_the_new_tasks_with_a_legend(smoke_run, tmp_path, drawn, capsys):
    first, second = tmp_path / "grown", tmp_path / "held"
    extend(smoke_run.run_dir, first, "reach-wall-v3", "--threshold", "1", "--grow-groups", "1")
    extend(first, second, "drawer-close-v3")  # an extend of an extend: both are new tasks
    capsys.readouterr()
    assert main(["analyze", "--pca", "--checkpoint", str(second), "--out", str(tmp_path / "o")]) == 0
    printed = capsys.readouterr().out.split()
    coords = pd.read_csv(next(p for p in printed if p.endswith(".csv")))
    assert list(coords["task"]) == ["reach", "push", "reach-wall", "drawer-close"]
    assert list(coords["group"]) == ["base", "base", "new", "new"]
    assert list(coords["grown"]) == [False, False, True, False]

    ((stem, fig),) = drawn
    assert stem.startswith("pca_")
    w_panel = fig.axes[0]
    legend = [t.get_text() for t in w_panel.get_legend().get_texts()]
    assert legend == [pca.BASE_GROUP.label, pca.NEW_GROUP.label, pca.GROWN_GROUP.label]
    assert "base task" in legend[0] and all("new task" in label for label in legend[1:])
    points = {c.get_label(): c for c in w_panel.collections if isinstance(c, PathCollection)}
    for label, rows in ((pca.BASE_GROUP.label, [0, 1]), (pca.NEW_GROUP.label, [3]),
                        (pca.GROWN_GROUP.label, [2])):
        np.testing.assert_allclose(points[label].get_offsets(),
                                   coords.loc[rows, ["pc1", "pc2"]].to_numpy(), atol=1e-9)
    base_colour, new_colour = (points[label].get_edgecolor()[0]
                               for label in (pca.BASE_GROUP.label, pca.NEW_GROUP.label))
    assert not np.allclose(base_colour, new_colour)
    assert points[pca.GROWN_GROUP.label].get_facecolor().size == 0  # hollow


def test_table6_marks_only_the_published_points(tmp_path, drawn):
    paper.table6_curves(tmp_path / "table6")
    ((_, fig),) = drawn
    ax = fig.axes[0]
    published = paper_results()
    published = published[published["table"] == 6]
    assert not [c for c in ax.collections if isinstance(c, PolyCollection)]  # no ± std bands
    assert {line.get_linestyle() for line in ax.get_lines()} == {"None"}
    series = {c.get_label(): c for c in ax.containers}
    assert set(series) == set(published["method"])
    for method, container in series.items():
        mine = published[published["method"] == method].sort_values("total_env_steps")
        marker_line = container.lines[0]
        assert marker_line.get_linestyle() == "None" and marker_line.get_marker() not in ("", "None")
        np.testing.assert_array_equal(marker_line.get_xdata(), mine["total_env_steps"].to_numpy(float))
        np.testing.assert_array_equal(marker_line.get_ydata(), mine["success_mean"].to_numpy(float))
