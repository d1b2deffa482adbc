"""The settings of ``paco extend``, its recipes and the named task sequences (cheap to import).

`ExtendOptions` is the one declaration of the settings: ``paco extend --help`` and the list of
``--set extend.KEY`` settings are built from its fields' types and docstrings, and `validate`
checks them all.
"""

from __future__ import annotations

import dataclasses
import difflib
import typing
from dataclasses import dataclass, replace
from typing import Literal

from paco.config import MAX_GROUPS, apply_overrides
from paco.errors import PacoError
from paco.helptext import attribute_docs

SearchStart = Literal["fresh", "candidate"]
GrowInit = Literal["fresh", "best"]
GrowAlpha = Literal["reset", "search"]
GrowCritic = Literal["fresh", "search", "shared"]
GrowW = Literal["one-hot", "learned"]
Method = Literal["paco", "finetune"]
Search = Literal["gradient", "cmaes"]

SEQUENCES: dict[str, tuple[str, ...]] = {
    # Five tasks that one-task SAC with the quick preset's settings learns from scratch within
    # a stage of 100k steps on a 2-core CPU, for the quick base (README, "Named sequences"):
    # drawer-close is held by its subspace, the others need growth there.
    "cpu5": ("drawer-close-v3", "door-close-v3", "coffee-button-v3", "reach-wall-v3",
             "window-open-v3"),
    # Continual World CW10, in its order.
    "cw10": (
        "hammer-v3", "push-wall-v3", "faucet-close-v3", "push-back-v3", "stick-pull-v3",
        "handle-press-side-v3", "push-v3", "shelf-place-v3", "window-close-v3",
        "peg-unplug-side-v3",
    ),
}


@dataclass(frozen=True)
class RecipeSettings:
    """How a stage's search and growth start: the settings a recipe fixes together (the growth
    study's, results/growth), each also reachable as --set extend.KEY=VALUE."""

    search_start: SearchStart = "fresh"
    """what the gradient search's critic and temperature start from: fresh (a new one-group
    critic and init_alpha, as from scratch) or candidate (a trainable copy of the base's shared
    critic, composed at w_new as it moves, and the best candidate's own temperature). The base
    is not changed either way."""
    grow_init: GrowInit = "best"
    """how the actor's new groups start: fresh (drawn as a new network's layers, so the new task
    starts as from scratch) or best (Φ composed at the best subspace point, so it starts acting
    as that point)."""
    grow_alpha: GrowAlpha = "search"
    """the new task's temperature after growth: reset (init_alpha, as from scratch) or search
    (where the gradient search left it)."""
    grow_critic: GrowCritic = "shared"
    """how the critic's new groups start: search (the new task's critic as the gradient search
    trained it), fresh (drawn anew, as from scratch) or shared (the base's shared critic
    composed at the best subspace point). The replay buffer is kept either way."""
    grow_w: GrowW = "one-hot"
    """w_new after growth: one-hot (it stays on the new groups, so they alone learn) or learned
    (it keeps learning, and can mix the frozen old groups into the new task's policy)."""
    search_patience: int = 10_000
    """a gradient search whose best success (the candidates' included) has not risen for this
    many env steps gives up, and growth gets its unused steps; 0 never gives up early."""


@dataclass(frozen=True)
class Recipe:
    """A named set of `RecipeSettings`, with the one line that ``--help`` shows for it."""

    summary: str
    settings: RecipeSettings


def _settings(start: SearchStart, init: GrowInit, alpha: GrowAlpha, critic: GrowCritic, w: GrowW,
              patience: int) -> RecipeSettings:
    return RecipeSettings(start, init, alpha, critic, w, patience)


DEFAULT_RECIPE = "best-point"
RECIPES: dict[str, Recipe] = {
    DEFAULT_RECIPE: Recipe("growth at the best point: its actor, shared critic and the search's α",
                           RecipeSettings()),
    # The growth study's recipes (results/growth/study.md): its run folders carry these names.
    "best-shared-p10k": Recipe("the growth study's name for best-point",
                               _settings("fresh", "best", "search", "shared", "one-hot", 10_000)),
    "best-shared": Recipe("best-point, with a search patience of 5k steps",
                          _settings("fresh", "best", "search", "shared", "one-hot", 5000)),
    "scratch": Recipe("growth as from scratch: new actor and critic groups, new α",
                      _settings("fresh", "fresh", "reset", "fresh", "one-hot", 5000)),
    "keep": Recipe("search and growth keep the best candidate's critic and α",
                   _settings("candidate", "best", "search", "search", "one-hot", 5000)),
    "fresh": Recipe("a new actor group and α, the search's critic, w_new learned",
                    _settings("fresh", "fresh", "reset", "search", "learned", 5000)),
    "fresh-fixed-w": Recipe("fresh, with w_new kept one-hot",
                            _settings("fresh", "fresh", "reset", "search", "one-hot", 5000)),
    "best": Recipe("growth before the study: best point, search's critic, w_new learned",
                   _settings("fresh", "best", "search", "search", "learned", 0)),
    "best-reset": Recipe("best, with a new α and a search patience of 5k steps",
                         _settings("fresh", "best", "reset", "search", "learned", 5000)),
}


@dataclass(frozen=True)
class ExtendOptions(RecipeSettings):
    """How each new task is learned (one stage per task): a recipe's settings, and the user's
    choices."""

    recipe: str | None = DEFAULT_RECIPE
    """The recipe the settings came from, before any --set extend.KEY (None: a run from before
    recipes, whose report records only the settings)."""
    method: Method = "paco"
    """paco (search the subspace, grow Φ if needed; the old tasks are kept bit for bit) or
    finetune (the baseline: all of Φ and w_new train on each new task for the stage's budget,
    nothing protected)."""
    search: Search = "gradient"
    """the subspace search: gradient (SAC training w_new only) or cmaes (an evolution strategy
    over w_new)."""
    search_steps: int = 20_000
    """env steps per task that the search may spend (SAC steps, or CMA-ES rollouts)."""
    threshold: float = 0.8
    """success in [0, 1] that counts as solved in the subspace."""
    grow_groups: int = 1
    """new parameter groups per layer when the search fails; 0 never grows."""
    grow_steps: int = 100_000
    """SAC env steps for the new groups after growth, plus any the search left unused."""
    eval_every: int = 5_000
    """env steps between SAC evaluations of the new task."""
    eval_episodes: int | None = None
    """episodes per score and per success table."""
    seed: int = 0
    """seed of the extension."""
    progress: bool = True
    tensorboard: bool = True
    """log each stage's curves as TensorBoard event files in OUT/tb/."""

    @property
    def budget(self) -> int:
        """A stage's learning env steps on its task: the search's, plus growth's if it may grow."""
        return self.search_steps + (self.grow_steps if self.grow_groups else 0)


SETTINGS = tuple(f.name for f in dataclasses.fields(RecipeSettings))
"""The keys of --set extend.KEY."""
_HINTS = typing.get_type_hints(ExtendOptions)
_DOCS = attribute_docs(RecipeSettings) | attribute_docs(ExtendOptions)


def choices(name: str) -> tuple[str, ...]:
    """The values a `Literal` field of `ExtendOptions` may take; () for any other field."""
    hint = _HINTS[name]
    return typing.get_args(hint) if typing.get_origin(hint) is Literal else ()


def option_help(name: str) -> str:
    """An `ExtendOptions` field's help: its docstring, and its default."""
    default = getattr(ExtendOptions(), name)
    shown = "the checkpoint's" if default is None else default
    return f"{_DOCS[name].rstrip('.')} (default: {shown})"


def label(name: str) -> str:
    """How the command line names a field: extend.KEY for a setting, else its flag."""
    return f"extend.{name}" if name in SETTINGS else "--" + name.replace("_", "-")


def _closest(word: str, names: typing.Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(names), n=1, cutoff=0.5)
    return f"; did you mean {close[0]}?" if close else ""


def recipe_settings(name: str) -> RecipeSettings:
    """The settings of the recipe ``name``; an unknown name is a one-line error."""
    if name not in RECIPES:
        raise PacoError(f"unknown recipe {name!r}; choose one of: {', '.join(RECIPES)}"
                        f"{_closest(name, RECIPES)}")
    return RECIPES[name].settings


def with_recipe(opts: ExtendOptions, name: str, sets: dict[str, str]) -> ExtendOptions:
    """``opts`` with the recipe ``name``'s settings, then the --set extend.KEY=VALUE ``sets``
    (keys without their extend. prefix; values parsed as ``paco train --set`` parses them)."""
    for key in sets:
        if key not in SETTINGS:
            known = [f"extend.{k}" for k in SETTINGS]
            raise PacoError(f"unknown setting extend.{key}; choose one of: {', '.join(known)}"
                            f"{_closest(f'extend.{key}', known)}")
    opts = replace(opts, recipe=name, **dataclasses.asdict(recipe_settings(name)))
    for key, value in sets.items():  # only the int settings can fail to parse
        try:
            opts = apply_overrides(opts, {key: value})
        except PacoError:
            raise PacoError(f"bad value for extend.{key}: {value!r} is not a whole number") from None
    return opts


def parse_sets(items: list[str]) -> dict[str, str]:
    """``["extend.grow_w=learned"]`` -> ``{"grow_w": "learned"}``; every key needs the prefix."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.startswith("extend."):
            raise PacoError(f"--set expects extend.KEY=VALUE, got {item!r}")
        out[key.removeprefix("extend.").strip()] = value.strip()
    return out


def validate(o: ExtendOptions) -> ExtendOptions:
    """Reject settings that cannot work, with one line naming the option: every `Literal`
    field against its choices, the recipe against `RECIPES`, the numbers against their range."""
    for f in dataclasses.fields(o):
        value, allowed = getattr(o, f.name), choices(f.name)
        if allowed and value not in allowed:
            raise PacoError(f"{label(f.name)} must be one of {', '.join(allowed)}, got {value!r}"
                            f"{_closest(str(value), allowed)}")
    if o.recipe is not None:
        recipe_settings(o.recipe)
    checks = [
        (0.0 <= o.threshold <= 1.0, f"--threshold must be in [0, 1], got {o.threshold:g}"),
        (o.search_steps >= 0, "--search-steps must be >= 0"),
        (0 <= o.grow_groups <= MAX_GROUPS, f"--grow-groups must be in [0, {MAX_GROUPS}]"),
        (o.grow_steps >= 0, "--grow-steps must be >= 0"),
        (o.search_patience >= 0, "extend.search_patience must be >= 0"),
        (o.eval_every >= 1, "--eval-every must be >= 1"),
        (o.eval_episodes is None or o.eval_episodes >= 1, "--eval-episodes must be >= 1"),
        (0 <= o.seed < 2**31, "--seed must be in [0, 2**31)"),
    ]
    for ok, message in checks:
        if not ok:
            raise PacoError(message)
    return o
