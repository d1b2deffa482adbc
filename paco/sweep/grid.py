"""What a sweep runs: seed and variant lists, the paper's recipes, and the grid of trials.

Everything here is pure and cheap to import; nothing starts a process or imports torch.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from paco.config import VARIANTS
from paco.counts import count
from paco.errors import PacoError

M = 1_000_000
TABLE6_POINTS = (1 * M, 2 * M, 3 * M, 5 * M, 10 * M, 15 * M, 20 * M)
BENCHMARK_TASKS = {"mt10": 10, "mt50": 50}


@dataclass(frozen=True)
class Recipe:
    """The paper's protocol for one table or figure, as the runs that reproduce it."""

    name: str
    view: str
    """The ``paco analyze`` flag that draws it."""
    benchmark: str
    goals: str
    variants: tuple[str, ...]
    seeds: tuple[int, ...]
    total_steps: int
    eval_every: int
    """Evaluation (and checkpoint) interval; divides every eval point."""
    eval_points: tuple[int, ...]
    """The total env steps at which the paper reports success."""
    num_groups: int
    source: str
    """Where in the paper each number comes from."""


TEN_SEEDS = tuple(range(10))  # A.2.3: "Training is repeated 10 times with different seeds."

RECIPES: dict[str, Recipe] = {
    r.name: r
    for r in (
        Recipe(
            "table4", "--tables", "mt10", "fixed", ("paco", "mtsac"), TEN_SEEDS, 20 * M, 1 * M,
            (20 * M,), 5,
            "Table 4 (MT10-fixed): PaCo and Multi-Task SAC are the rows paco implements; the "
            "paper gives no step count for it, so the MT10 protocol of A.1.3 (20M total) is used; "
            "K=5 as in Figure 7's 5-D vectors for MT10-fixed",
        ),
        Recipe(
            "table5", "--tables", "mt50", "random", ("paco", "mtsac"), TEN_SEEDS, 100 * M, 1 * M,
            (100 * M,), 20,
            "Table 5 (MT50-rand): 100M env steps over all tasks and K=20 parameter groups "
            "(A.1.2); PaCo and Multi-Task SAC rows",
        ),
        Recipe(
            "table6", "--tables", "mt10", "random", ("paco", "mtsac"), TEN_SEEDS, 20 * M, 1 * M,
            TABLE6_POINTS, 5,
            "Table 6 (MT10-rand): success at 1M, 2M, 3M, 5M, 10M, 15M and 20M total env steps "
            "(A.1.3); PaCo and Multi-Task SAC rows; K=5 (Table 7)",
        ),
        Recipe(
            "figure5", "--curves", "mt10", "random", ("paco", "maskout", "vanilla"), TEN_SEEDS,
            20 * M, 1 * M, TABLE6_POINTS, 5,
            "Figure 5 (A.1.1): PaCo, PaCo-Maskout and PaCo-Vanilla on MT10-rand to 20M steps, "
            "not stopped early; the Table 6 steps as marks on a curve evaluated every 1M; K=5 "
            "(Table 7)",
        ),
    )
}


@dataclass(frozen=True)
class Plan:
    """A recipe after ``--scale``: its ``--set`` items and the eval points the runs will hold."""

    recipe: str
    view: str
    scale: float
    settings: tuple[str, ...]
    eval_points: tuple[int, ...]
    variants: tuple[str, ...]
    seeds: tuple[int, ...]


def plan(name: str, scale: float = 1.0) -> Plan:
    """Expand recipe ``name`` with its steps and eval points multiplied by ``scale``.

    Scaled values are rounded to whole numbers of vector steps (one step of every task), and
    the steps and eval points to whole evaluation intervals, so every eval point is a row
    of each run's metrics.csv.
    """
    if name not in RECIPES:
        raise PacoError(f"unknown recipe {name!r}; choose one of: {', '.join(RECIPES)}")
    if not 0 < scale <= 1:
        raise PacoError(f"--scale must be in (0, 1], got {scale}")
    r = RECIPES[name]
    n = BENCHMARK_TASKS[r.benchmark]
    every = max(n, round(r.eval_every * scale / n) * n)

    def on_grid(steps: int) -> int:
        return max(every, round(steps * scale / every) * every)

    steps = on_grid(r.total_steps)
    settings = (
        f"env.benchmark={r.benchmark}",
        "env.tasks=",
        f"env.goals={r.goals}",
        f"agent.num_groups={r.num_groups}",
        f"total_steps={steps}",
        f"eval_every={every}",
    )
    points = tuple(sorted({on_grid(p) for p in r.eval_points}))
    return Plan(r.name, r.view, scale, settings, points, r.variants, r.seeds)


def parse_seeds(text: str) -> list[int]:
    """``"0-9"``, ``"0,3,5-7"`` -> the listed seeds, in order; repeats are an error."""
    seeds: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            first, last = count(lo), count(hi) if sep else count(lo)
        except ValueError:
            raise PacoError(
                f"--seeds expects seeds and ranges such as 0-9 or 0,3,5-7, got {text!r}"
            ) from None
        if last < first:
            raise PacoError(f"--seeds range {part!r} runs backwards")
        seeds.extend(range(first, last + 1))
    if not seeds:
        raise PacoError("--seeds needs at least one seed")
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise PacoError(f"--seeds lists seed {repeated[0]} more than once")
    return seeds


def parse_variants(text: str) -> list[str]:
    """``"paco,maskout"`` -> ``["paco", "maskout"]``, checked against the known variants."""
    variants = [v.strip() for v in text.split(",") if v.strip()]
    if not variants:
        raise PacoError("--variant needs at least one variant")
    for v in variants:
        if v not in VARIANTS:
            raise PacoError(f"unknown variant {v!r}; choose from: {', '.join(VARIANTS)}")
    if len(set(variants)) != len(variants):
        raise PacoError("--variant lists a variant more than once")
    return variants


def grid(variants: list[str], seeds: list[int]) -> list[tuple[str, int]]:
    """The trials of a sweep, variant-major: ``[(variant, seed), ...]``."""
    return [(v, s) for v in variants for s in seeds]


@dataclass
class Trial:
    """One ``paco train`` run of a sweep and what is known about it."""

    name: str
    """Also its run folder and log file name inside the sweep folder."""
    variant: str
    seed: int
    args: list[str]
    """``paco train`` arguments, without ``--run-dir``, ``--resume`` and ``--no-progress``."""
    total_steps: int
    """The env steps a finished run reaches."""
    state: str = "pending"
    """pending, queued, running, done, failed or interrupted."""
    attempts: int = 0
    returncodes: list[int | None] = field(default_factory=list)
    env_steps: int = 0
    success: float | None = None
    """Mean success of the newest evaluation."""
    final_success: float | None = None
    """Mean success of the final evaluation, once done."""
    error: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "run_dir": self.name, "log": f"{self.name}.log"}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Trial:
        keep = {k: v for k, v in data.items() if k not in ("run_dir", "log")}
        return cls(**keep)
