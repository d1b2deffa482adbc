"""paco extend --recipe and --set extend.KEY: what each recipe resolves to, overrides, bad
names, and the help built from `ExtendOptions` (no training: the command line only)."""

from __future__ import annotations

import dataclasses

import pytest

from continual.options import DEFAULT_RECIPE, RECIPES, SETTINGS, ExtendOptions, RecipeSettings
from paco.cli import build_parser, main
from paco.commands.extend import options_from_args

KEYS = ("search_start", "grow_init", "grow_alpha", "grow_critic", "grow_w", "search_patience")
DOCUMENTED = {
    # the growth study's recipes (results/README.md section 5, results/growth/study.md)
    "best-point": ("fresh", "best", "search", "shared", "one-hot", 10_000),
    "best-shared-p10k": ("fresh", "best", "search", "shared", "one-hot", 10_000),
    "best-shared": ("fresh", "best", "search", "shared", "one-hot", 5000),
    "scratch": ("fresh", "fresh", "reset", "fresh", "one-hot", 5000),
    "keep": ("candidate", "best", "search", "search", "one-hot", 5000),
    "fresh": ("fresh", "fresh", "reset", "search", "learned", 5000),
    "fresh-fixed-w": ("fresh", "fresh", "reset", "search", "one-hot", 5000),
    "best": ("fresh", "best", "search", "search", "learned", 0),
    "best-reset": ("fresh", "best", "reset", "search", "learned", 5000),
}


def options(*argv: str) -> ExtendOptions:
    """The options that ``paco extend ARGV`` describes."""
    return options_from_args(build_parser().parse_args(["extend", "--new-task", "reach-wall-v3", *argv]))


def settings(opts: ExtendOptions) -> tuple:
    return tuple(getattr(opts, key) for key in KEYS)


def test_every_recipe_resolves_to_its_documented_settings():
    assert SETTINGS == KEYS and set(RECIPES) == set(DOCUMENTED)
    for name, expected in DOCUMENTED.items():
        opts = options("--recipe", name)
        assert settings(opts) == expected, name
        assert opts.recipe == name
    # no --recipe: the default, which is the study's best-shared-p10k and the fields' defaults
    assert options().recipe == DEFAULT_RECIPE == "best-point"
    assert settings(options()) == DOCUMENTED["best-shared-p10k"]
    assert dataclasses.asdict(RecipeSettings()) == dict(zip(KEYS, DOCUMENTED["best-point"], strict=True))


def test_set_overrides_one_setting_of_the_recipe_and_nothing_else():
    opts = options("--recipe", "scratch", "--set", "extend.grow_w=learned",
                   "--set", "extend.search_patience=2e3")
    assert settings(opts) == ("fresh", "fresh", "reset", "fresh", "learned", 2000)
    assert opts.recipe == "scratch"  # the recipe the settings came from
    # the flags stay flags, beside the recipe
    opts = options("--recipe", "keep", "--search-steps", "2e4", "--method", "finetune")
    assert (opts.search_steps, opts.method, opts.search_start) == (20_000, "finetune", "candidate")


def test_the_benchmarks_command_line_keeps_its_meaning():
    """The running benchmark's flags: the default recipe, and the flags' values."""
    opts = options("--checkpoint", "quick", "--search-steps", "20000", "--grow-steps", "40000",
                   "--eval-every", "5000", "--eval-episodes", "10", "--out", "x", "--seed", "3",
                   "--no-progress", "--no-tensorboard", "--method", "finetune")
    assert opts == ExtendOptions(method="finetune", search_steps=20_000, grow_steps=40_000,
                                 eval_every=5000, eval_episodes=10, seed=3, progress=False,
                                 tensorboard=False)


@pytest.mark.parametrize(("argv", "message"), [
    (["--recipe", "scrach"], "unknown recipe 'scrach'; choose one of: best-point, "),
    (["--recipe", "scrach"], "did you mean scratch?"),
    (["--set", "extend.grow_critc=fresh"], "did you mean extend.grow_critic?"),
    (["--set", "extend.grow_critc=fresh"], "choose one of: extend.search_start, extend.grow_init"),
    (["--set", "extend.grow_w=lerned"], "extend.grow_w must be one of one-hot, learned, got 'lerned'"),
    (["--set", "extend.search_patience=1.5"], "extend.search_patience: '1.5' is not a whole number"),
    (["--set", "extend.search_patience=-1"], "extend.search_patience must be >= 0"),
    (["--set", "grow_w=learned"], "--set expects extend.KEY=VALUE, got 'grow_w=learned'"),
    (["--method", "fintune"], "--method must be one of paco, finetune, got 'fintune'; did you mean"),
])
def test_bad_recipes_and_settings_are_one_line_errors(capsys, argv, message):
    assert main(["extend", "--new-task", "reach-wall-v3", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("paco extend: error: ") and err.count("\n") == 1, err
    assert message in err, err


def test_help_lists_every_recipe_on_one_line_and_documents_every_flag():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices["extend"]
    text = sub.format_help()
    assert "``" not in text
    for action in sub._actions:
        assert action.help, action.option_strings
    lines = text.splitlines()
    for name, recipe in RECIPES.items():
        (line,) = [x for x in lines if x.split()[:1] == [name]]
        assert line.split(None, 1)[1] == recipe.summary and len(line) <= 100, line
    for key in SETTINGS:
        assert f"extend.{key}=" in text
    for gone in ("--grow-init", "--grow-alpha", "--grow-critic", "--grow-w", "--search-start",
                 "--search-patience"):
        assert gone not in text
