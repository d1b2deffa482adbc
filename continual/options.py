"""The settings of ``paco extend`` and the named task sequences (cheap to import)."""

from __future__ import annotations

from dataclasses import dataclass

from paco.config import MAX_GROUPS
from paco.errors import PacoError

METHODS = ("paco", "finetune")
SEARCHES = ("gradient", "cmaes")
SEARCH_STARTS = ("fresh", "candidate")
GROW_INITS = ("fresh", "best")
GROW_ALPHAS = ("reset", "search")
GROW_CRITICS = ("fresh", "search", "shared")
GROW_WS = ("one-hot", "learned")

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
class ExtendOptions:
    """How each new task is learned (one stage per task)."""

    method: str = "paco"
    """``paco`` (search the subspace, grow Φ if needed; the old tasks are kept bit for bit) or
    ``finetune`` (the baseline: train all of Φ and w_new on the new task, nothing kept)."""
    search: str = "gradient"
    """``gradient`` (SAC training w_new only) or ``cmaes`` (evolution strategy over w_new)."""
    search_start: str = "fresh"
    """What the gradient search's critic and temperature start from: ``fresh`` (a new
    one-group critic and ``init_alpha``, as from scratch) or ``candidate`` (a trainable copy
    of the base's shared critic, composed at w_new as it moves, and the best candidate's own
    temperature: the old task's, or for the mean of the old w the geometric mean of theirs),
    so that the search starts with the values of the point it starts from. The base is not
    changed either way."""
    search_steps: int = 20_000
    """Env steps the search may spend on the new task (SAC steps, or CMA-ES rollouts)."""
    threshold: float = 0.8
    """Success that counts as solved in the subspace."""
    grow_groups: int = 1
    """New parameter groups per layer when the search fails; 0 never grows."""
    grow_steps: int = 100_000
    """SAC env steps for the new groups after growth, plus any the search left unused."""
    grow_init: str = "best"
    """How the actor's new groups start: ``fresh`` (drawn as a new network's layers, so the
    new task starts as from scratch) or ``best`` (Φ composed at the best subspace point, so it
    starts acting as that point)."""
    grow_alpha: str = "search"
    """The new task's temperature after growth: ``reset`` (``init_alpha``, as from scratch) or
    ``search`` (where the gradient search left it)."""
    grow_critic: str = "shared"
    """How the critic's new groups start: ``search`` (the new task's own critic as the gradient
    search trained it, on the subspace point's behaviour and temperature), ``fresh`` (drawn
    anew, as from scratch) or ``shared`` (the base's shared critic composed at the best
    subspace point, as the actor's are with ``grow_init="best"``). The replay buffer is kept
    either way."""
    grow_w: str = "one-hot"
    """w_new after growth: ``one-hot`` (it stays on the new groups, so they alone learn) or
    ``learned`` (it keeps learning, and can mix the frozen old groups into the new task's
    actor and critic)."""
    search_patience: int = 10_000
    """A gradient search whose best success (the candidates' included) has not risen for this
    many env steps gives up, and growth gets its unused steps; 0 never gives up early."""
    eval_every: int = 5_000
    """Env steps between SAC evaluations of the new task."""
    eval_episodes: int | None = None
    """Episodes per score and per success table (None: the checkpoint's eval_episodes)."""
    seed: int = 0
    progress: bool = True
    tensorboard: bool = True
    """Log each stage's curves as TensorBoard event files in ``OUT/tb/``."""

    @property
    def budget(self) -> int:
        """A stage's learning env steps on its task: the search's, plus growth's if it may grow."""
        return self.search_steps + (self.grow_steps if self.grow_groups else 0)


def validate(o: ExtendOptions) -> ExtendOptions:
    """Reject settings that cannot work, with one line naming the option."""
    checks = [
        (o.method in METHODS, f"--method must be one of {', '.join(METHODS)}"),
        (o.search in SEARCHES, f"--search must be one of {', '.join(SEARCHES)}"),
        (o.search_start in SEARCH_STARTS,
         f"--search-start must be one of {', '.join(SEARCH_STARTS)}"),
        (0.0 <= o.threshold <= 1.0, f"--threshold must be in [0, 1], got {o.threshold:g}"),
        (o.search_steps >= 0, "--search-steps must be >= 0"),
        (0 <= o.grow_groups <= MAX_GROUPS, f"--grow-groups must be in [0, {MAX_GROUPS}]"),
        (o.grow_steps >= 0, "--grow-steps must be >= 0"),
        (o.grow_init in GROW_INITS, f"--grow-init must be one of {', '.join(GROW_INITS)}"),
        (o.grow_alpha in GROW_ALPHAS, f"--grow-alpha must be one of {', '.join(GROW_ALPHAS)}"),
        (o.grow_critic in GROW_CRITICS,
         f"--grow-critic must be one of {', '.join(GROW_CRITICS)}"),
        (o.grow_w in GROW_WS, f"--grow-w must be one of {', '.join(GROW_WS)}"),
        (o.search_patience >= 0, "--search-patience must be >= 0"),
        (o.eval_every >= 1, "--eval-every must be >= 1"),
        (o.eval_episodes is None or o.eval_episodes >= 1, "--eval-episodes must be >= 1"),
        (0 <= o.seed < 2**31, "--seed must be in [0, 2**31)"),
    ]
    for ok, message in checks:
        if not ok:
            raise PacoError(message)
    return o
