"""``paco analyze --report``: the generated blocks of ``results/README.md``, rebuilt from records.

The page is prose written by hand around blocks that code writes. A block stands between
``<!-- report:begin NAME -->`` and ``<!-- report:end -->`` lines, and each NAME maps to one
function of `BUILDERS` that builds the block's markdown from committed records (run folders'
``config.json``, ``metrics.csv`` and ``extension.json``, CSVs under ``results/``, the shipped
bases' manifests, the paper's numbers in ``analysis/data``). Rewriting replaces every block's
body and leaves the prose alone; checking compares them and names each block that differs, so
a number typed into a block by hand, or a record changed without the page, is caught.
"""

from __future__ import annotations

import csv
import json
import os
import re
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from analysis.benchmark import Side, Summary, summarize
from analysis.intervals import iqm_ci, mean_ci
from continual.record import ExtensionRecord, SequenceMetrics, StageRecord, read_record
from continual.report import Curve, forward_transfer, mean_curve, reference_curve, steps_to
from paco.envs import short_name
from paco.errors import PacoError

ROOT = Path(__file__).resolve().parents[1]
"""The repository root: every record path of a block is relative to it."""
PAGE = Path("results/README.md")
BEGIN = re.compile(r"^<!-- report:begin ([a-z0-9-]+) -->$")
END = "<!-- report:end -->"
THRESHOLD = 0.8
"""Success that counts as learned: `paco extend`'s default threshold, and the growth study's."""


@dataclass(frozen=True)
class Block:
    """One generated block: its name and the lines of its body (``start`` up to ``end``)."""

    name: str
    start: int
    end: int


def find_blocks(lines: list[str]) -> list[Block]:
    """Every block of a page's lines; an unclosed, nested or unknown block is an error."""
    blocks, open_at, name = [], None, ""
    for i, line in enumerate(lines):
        found = BEGIN.match(line.rstrip("\n"))
        if found:
            if open_at is not None:
                raise PacoError(f"report block {name} (line {open_at}) is not closed before line {i + 1}")
            open_at, name = i + 1, found.group(1)
            if name not in BUILDERS:
                raise PacoError(f"report block {name} (line {i + 1}) has no builder; known: "
                                + ", ".join(sorted(BUILDERS)))
        elif line.rstrip("\n") == END:
            if open_at is None:
                raise PacoError(f"line {i + 1}: {END} without a report:begin line")
            blocks.append(Block(name, open_at, i))
            open_at = None
    if open_at is not None:
        raise PacoError(f"report block {name} (line {open_at}) has no {END} line")
    return blocks


class Records:
    """Committed records under a root; a missing or unreadable one is a one-line error that
    names it."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def path(self, rel: str) -> Path:
        full = self.root / rel
        if not full.exists():
            raise PacoError(f"record {rel} is missing")
        return full

    def json(self, rel: str) -> Any:
        try:
            return json.loads(self.path(rel).read_text())
        except (OSError, ValueError) as e:
            raise PacoError(f"record {rel} is not readable JSON: {e}") from None

    def extension(self, rel: str) -> ExtensionRecord:
        """The ``extension.json`` at ``rel`` as `continual.record` reads it."""
        return read_record(self.path(rel))

    def rows(self, rel: str) -> list[dict[str, str]]:
        with open(self.path(rel), newline="") as f:
            return list(csv.DictReader(f))

    def folders(self, rel: str, pattern: str) -> list[Path]:
        """The folders matching ``pattern`` under ``rel``, by name; none is an error."""
        found = sorted(p for p in self.path(rel).glob(pattern) if p.is_dir())
        if not found:
            raise PacoError(f"record {rel}/{pattern} is missing (no such run folder)")
        return found


# ---------------------------------------------------------------- formatting and intervals

def _f(x: float | None, digits: int = 2) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}".replace("-", "−")


def _k(steps: float | None) -> str:
    """Env steps as 25k or 2.19M; None (a threshold never reached) as never."""
    if steps is None:
        return "never"
    return f"{steps / 1e6:.2f}M" if steps >= 1e6 else f"{steps / 1000:g}k"


def _table(head: list[str], rows: Iterable[list[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
            *("| " + " | ".join(r) + " |" for r in rows)]


def _interval(values: list[float]) -> str:
    """Mean over seeds with its 95 % bootstrap interval and n."""
    return mean_ci(values, seed=0).format().replace("-", "−")


def _iqm(scores_by_task: dict[str, list[float]]) -> str:
    """Interquartile mean of the task × seed runs with its stratified bootstrap 95 % interval."""
    return f"{iqm_ci(scores_by_task, seed=0).format().replace('-', '−')}, {len(scores_by_task)} tasks"


def _from_repo(path: str) -> str:
    """A recorded path from its ``checkpoints`` or ``results`` folder on, whether the record
    holds it absolute (older records) or relative to the repository root."""
    parts = Path(path).parts
    start = next((i for i, p in enumerate(parts) if p in ("checkpoints", "results")), 0)
    return Path(*parts[start:]).as_posix()


def _curve_text(curve: Curve) -> str:
    return " ".join(f"{y:.1f}" for _, y in curve)


def _after_zero(stage: StageRecord) -> str:
    """The stage's success at each evaluated step after 0, one value a step: where search and
    growth both evaluated one, growth's (`StageRecord.curve` puts it last)."""
    return _curve_text(sorted(dict(p for p in stage.curve if p[0] > 0).items()))


# ---------------------------------------------------------------- run records

@dataclass(frozen=True)
class ExtensionRun:
    """One single-stage ``paco extend`` run of a study, as its records give it."""

    name: str
    recipe: str
    record: ExtensionRecord
    commit: str

    @property
    def stage(self) -> StageRecord:
        return self.record.stages[0]

    @property
    def task(self) -> str:
        return self.stage.task

    @property
    def seed(self) -> int:
        return int(self.record.options["seed"])

    @property
    def curve(self) -> Curve:
        """Search then growth (`StageRecord.curve`: where both evaluated a step, growth's last)."""
        return self.stage.curve

    @property
    def budget(self) -> int:
        options = self.record.options
        return int(options["search_steps"]) + int(options["grow_steps"])


def extension_runs(rec: Records, rel: str) -> list[ExtensionRun]:
    """Every extension run folder under ``rel``, named RECIPE-TASK-sSEED as the growth study
    names them; the task and seed are the record's, the recipe what the name adds."""
    runs = []
    for folder in rec.folders(rel, "*"):
        if folder.name.startswith("ref-"):
            continue
        base = f"{rel}/{folder.name}"
        record = rec.extension(f"{base}/extension.json")
        suffix = f"-{record.stages[0].task}-s{record.options['seed']}"
        if not folder.name.endswith(suffix):
            raise PacoError(f"record {base} is not named RECIPE{suffix}")
        commit = rec.json(f"{base}/config.json")["versions"].get("paco_commit", "")
        runs.append(ExtensionRun(folder.name, folder.name.removesuffix(suffix), record, commit))
    return runs


def reference_curves(rec: Records, rel: str, task: str) -> list[Curve]:
    """The from-scratch curves of ``task`` under ``rel`` (folders ref-TASK-sSEED), by seed."""
    folders = rec.folders(rel, f"ref-{task}-s*")
    for folder in folders:
        rec.path(f"{rel}/{folder.name}/metrics.csv")
    return [reference_curve(folder)[1] for folder in folders]


def ft(run: ExtensionRun, refs: list[Curve]) -> float | None:
    """The run's forward transfer against the mean of its task's reference curves."""
    return forward_transfer(run.curve, mean_curve(refs), run.budget)


def metric_rows(rec: Records, rel: str, column: str, after: float = -1.0) -> list[tuple[int, float]]:
    """(env steps, value) of one metrics.csv column, at rows past ``after`` that logged it."""
    rows = rec.rows(rel)
    if rows and column not in rows[0]:
        raise PacoError(f"record {rel} has no column {column}")
    return [(int(float(r["env_steps"])), float(r[column])) for r in rows
            if r[column] != "" and float(r["env_steps"]) > after]


def checkpoint_step(rec: Records, rel: str) -> int:
    """The env steps of the newest checkpoint file in a run folder's checkpoints/."""
    files = sorted(rec.path(f"{rel}/checkpoints").glob("step_*.ckpt"))
    if not files:
        raise PacoError(f"record {rel}/checkpoints/step_*.ckpt is missing")
    return int(files[-1].stem.split("_")[1])


# ---------------------------------------------------------------- builders: setup

SOFTWARE_GROUPS = (
    ("the shipped `transfer` base", "checkpoints", "transfer"),
    ("its parked runs", "checkpoints/in-progress", "*"),
    ("the shipped `quick` base", "checkpoints", "quick"),
    ("extensions of `transfer` and their references", "results/transfer", "study-*/runs/*"),
    ("the growth study on `quick`", "results/growth/runs", "*"),
)
VERSION_KEYS = ("python", "torch", "metaworld", "mujoco", "gymnasium", "numpy")


def build_software(rec: Records) -> str:
    """The versions and commits each group of run records gives, with the runs whose tree
    was not clean (``+dirty``: uncommitted changes beside the recorded commit)."""
    rows = []
    for label, rel, pattern in SOFTWARE_GROUPS:
        configs = [(p.name, json.loads((p / "config.json").read_text()))
                   for p in rec.folders(rel, pattern) if (p / "config.json").exists()]
        if not configs:
            raise PacoError(f"record {rel}/{pattern}/config.json is missing")
        cells = [", ".join(sorted({str(c["versions"].get(k, "?")) for _, c in configs}))
                 for k in VERSION_KEYS]
        commits = {c["versions"].get("paco_commit", "?") for _, c in configs}
        dirty = sorted(name for name, c in configs if c["versions"].get("paco_commit", "").endswith("+dirty"))
        marked = (", ".join(f"`{d}`" for d in dirty) if len(dirty) <= 3 else f"{len(dirty)} of them")
        rows.append([label, str(len(configs)), *cells, str(len(commits)), marked or "none"])
    head = ["records", "runs", "Python", "torch", "Meta-World", "MuJoCo", "gymnasium", "numpy",
            "commits", "`+dirty` trees"]
    return "\n".join(_table(head, rows))


def build_transfer_base(rec: Records) -> str:
    """The shipped transfer base: its checkpoint, reward, and `paco eval`'s measurement."""
    m = rec.json("checkpoints/transfer/manifest.json")
    ev = m["evaluation"]
    change = next(c for c in m["continued_from"] if "changed" in c)
    weights = change["changed"]["env.drawer_open_weights"]["to"]
    lines = [f"Checkpoint at {m['env_steps']:,} env steps (seed {m['seed']}, {m['goals']} goals, "
             f"{m['episode_length']}-step episodes, reward {m['reward_version']}); drawer-open's "
             f"caging and opening terms weighted {weights[0]:g} / {weights[1]:g} from "
             f"{change['env_steps']:,} steps on, Meta-World's own reward before. "
             f"`{ev['command']}`: {ev['episodes']} episodes per task, {ev['distinct_episodes']} distinct.",
             ""]
    rows = [[short_name(t), _f(ev["success"][t]), f"{ev['mean_return'][t]:,.0f}"] for t in m["tasks"]]
    lines += _table(["task", "success", "mean return per episode"], rows)
    return "\n".join(lines)


def _evaluations(rec: Records, metrics: str, tasks: list[str],
                 after: float) -> dict[str, list[tuple[int, float]]]:
    """Each task's evaluated success in one metrics.csv, past ``after`` env steps."""
    return {t: metric_rows(rec, metrics, f"success_{t}", after) for t in tasks}


def build_transfer_run(rec: Records) -> str:
    """What the shipped base's run did under the new weights: its own fixed-goal evaluations
    from the change of reward to where it was parked."""
    rel = "checkpoints/in-progress/transfer-w0416"
    config = rec.json(f"{rel}/config.json")
    fork = next(f for f in config["forked_from"] if "changed" in f)
    tasks = config["tasks"]
    evals = _evaluations(rec, f"{rel}/metrics.csv", tasks, fork["env_steps"])
    shipped = rec.json("checkpoints/transfer/manifest.json")["env_steps"]
    rows = []
    for t in tasks:
        hits = [s for s, v in evals[t] if v >= THRESHOLD]
        where = ", ".join(_k(s) for s in hits) if len(hits) < len(evals[t]) else "every one"
        rows.append([short_name(t), f"{len(hits)} of {len(evals[t])}", where or "none"])
    first = {t: steps_to(metric_rows(rec, f"{rel}/metrics.csv", f"success_{t}"), 1.0) for t in tasks}
    lines = [f"The run from the change of reward ({fork['env_steps']:,}) to its last evaluation "
             f"({_k(evals[tasks[0]][-1][0])}); parked at {checkpoint_step(rec, rel):,} steps; "
             f"the shipped checkpoint is its {shipped:,}. Each evaluation is "
             f"{config['config']['eval_episodes']} deterministic episodes of the fixed goal "
             f"(initial noise {config['config']['eval_init_noise']:g}: one episode repeated).", ""]
    lines += _table(["task", f"evaluations at ≥ {THRESHOLD:g}", "at"], rows)
    lines += ["", "First evaluation at 1.0 in the run's whole history: "
              + ", ".join(f"{short_name(t)} {_k(first[t])}" for t in tasks) + "."]
    return "\n".join(lines)



def _span(values: list[tuple[int, float]]) -> str:
    """The range of a run's evaluations, e.g. 0.0–1.0."""
    ys = [v for _, v in values]
    return f"{min(ys):.1f}–{max(ys):.1f}"


def build_transfer_seed1(rec: Records) -> str:
    """Seed 1 of the base set: the weighted continuation from its parked checkpoint, and the
    paper-reward continuation in which mask-and-reset locked reach out."""
    rel = "checkpoints/in-progress/transfer-s1-w0416"
    config = rec.json(f"{rel}/config.json")
    tasks = config["tasks"]
    fork = next(f for f in config["forked_from"] if "changed" in f)["env_steps"]
    weighted = _evaluations(rec, f"{rel}/metrics.csv", tasks, fork)
    weighted_masked = metric_rows(rec, f"{rel}/metrics.csv", "extreme_reach-v3", fork)
    locked = "results/transfer/transfer-s1-metrics.csv"
    masked = metric_rows(rec, locked, "extreme_reach-v3")
    onset = next(s for s, v in masked if v >= 1000)  # the first interval masked nearly throughout
    paper = _evaluations(rec, locked, tasks, onset - 1)
    longest = max(v for _, v in metric_rows(rec, locked, "masked_streak_reach-v3"))
    rows = [[f"`transfer-s1-w0416`: weighted reward from {fork:,}",
             f"{checkpoint_step(rec, rel) - fork:,}", *(_span(weighted[t]) for t in tasks),
             f"{sum(v for _, v in weighted_masked):,.0f}"],
            [f"`transfer-s1` continued under the paper's reward, evaluations {_k(onset)}–{_k(masked[-1][0])}",
             "", *(_span(paper[t]) for t in tasks),
             f"{sum(v for s, v in masked if s >= onset):,.0f} (longest unbroken run {longest:,.0f})"]]
    head = ["run (seed 1)", "steps after the fork",
            *(f"{short_name(t)}: range of evaluations" for t in tasks), "masked reach updates"]
    return "\n".join(_table(head, rows))


# ---------------------------------------------------------------- builders: extension studies

def _study(rec: Records, rel: str) -> tuple[list[ExtensionRun], dict[str, list[Curve]]]:
    """A study's extension runs and, per task, its reference curves (one per seed)."""
    runs = extension_runs(rec, rel)
    return runs, {t: reference_curves(rec, rel, t) for t in sorted({r.task for r in runs})}


def _seeds(runs: list[ExtensionRun], recipe: str) -> str:
    return ", ".join(str(s) for s in sorted({r.seed for r in runs if r.recipe == recipe}))


def build_study_setup(rec: Records, rel: str) -> str:
    """What a study ran: base, tasks, budget, evaluation, seeds, recipes, and the runs'
    recorded commits."""
    runs, refs = _study(rec, rel)
    first = runs[0]
    config = rec.json(f"{rel}/{first.name}/config.json")
    base = _from_repo(str(config.get("extended_from", "?")))
    episodes, options = first.stage.episodes, first.record.options
    distinct = "?" if first.stage.distinct_episodes is None else first.stage.distinct_episodes
    items = [
        f"base: `{base}`",
        "new tasks: " + ", ".join(short_name(t) for t in refs),
        f"budget: {_k(first.budget)} env steps per task (search ≤ {_k(options['search_steps'])}, "
        f"then growth), evaluated every {_k(options['eval_every'])}",
        f"evaluation: {episodes} episodes per point ({distinct} distinct)",
        "recipes: " + ", ".join(f"`{r}` (extension seeds {_seeds(runs, r)})"
                                for r in sorted({x.recipe for x in runs})),
        "references from scratch: " + ", ".join(f"{short_name(t)} {len(c)} seed(s)" for t, c in refs.items()),
        f"commits recorded: {len({r.commit for r in runs})} "
        f"({sum(r.commit.endswith('+dirty') for r in runs)} of {len(runs)} extension trees `+dirty`)",
    ]
    return "\n".join(f"- {item}" for item in items)


def build_extension_runs(rec: Records, rel: str) -> str:
    """One row per extension run: decision, K, the search, the stage's curve, first ≥ 0.8,
    forward transfer against the mean reference, and forgetting."""
    runs, refs = _study(rec, rel)
    rows = []
    for r in sorted(runs, key=lambda x: (x.task, x.recipe, x.seed)):
        s = r.stage
        chosen = next(c for c in s.search.candidates if c.chosen)
        learned = "none: held by a candidate" if s.steps == 0 else _after_zero(s)
        rows.append([f"`{r.name}`", s.decision, f"{s.k_before} → {s.k_after}",
                     f"{chosen.name} ({chosen.success:.1f})", _k(s.search.steps),
                     learned, _k(steps_to(r.curve, THRESHOLD)), _f(ft(r, refs[r.task])),
                     f"{s.old_tasks.max_abs_action_diff:g}"])
    head = ["run", "decision", "K", "best candidate (success)", "search steps",
            "success at each evaluation after step 0", f"first ≥ {THRESHOLD:g}", "FT",
            "max \\|Δaction\\| on old tasks"]
    return "\n".join(_table(head, rows))


def build_references(rec: Records, rel: str) -> str:
    """The from-scratch references of a study: success at each evaluation, first ≥ 0.8."""
    rows = []
    for folder in rec.folders(rel, "ref-*"):
        task, curve = reference_curve(folder)
        seed = folder.name.rsplit("-s", 1)[1]
        rows.append([short_name(task), seed, _curve_text(curve), _k(steps_to(curve, THRESHOLD))])
    return "\n".join(_table(["task", "seed", "success at each evaluation", f"first ≥ {THRESHOLD:g}"], rows))


def build_recipe_summary(rec: Records, rel: str) -> str:
    """Recipe × task: forward transfer as a mean with its bootstrap interval over extension
    seeds; then, per recipe run on every task, the interquartile mean over tasks."""
    runs, refs = _study(rec, rel)
    recipes = sorted({r.recipe for r in runs})
    tasks = list(refs)
    cells: dict[tuple[str, str], list[float]] = {}
    for r in runs:
        value = ft(r, refs[r.task])
        if value is not None:
            cells.setdefault((r.recipe, r.task), []).append(value)
    broad = [set(t for (r, t) in cells if r == recipe) for recipe in recipes]
    wide = [b for b in broad if len(b) >= 3]  # recipes run on a few tasks at least
    common = sorted(set.intersection(*wide)) if wide else []
    rows = [["from scratch: first ≥ 0.8 per reference seed",
             *(", ".join(_k(steps_to(c, THRESHOLD)) for c in refs[t]) for t in tasks)]
            + ([""] if common else [])]
    for recipe in recipes:
        mine = {t: cells[(recipe, t)] for t in tasks if (recipe, t) in cells}
        row = [f"`{recipe}`", *(_interval(mine[t]) if t in mine else "" for t in tasks)]
        if common:
            row.append(_iqm({t: mine[t] for t in common}) if set(common) <= set(mine) else "")
        rows.append(row)
    head = ["recipe", *(short_name(t) for t in tasks)]
    if common:
        head.append("IQM over " + ", ".join(short_name(t) for t in common) + " [95 % CI]")
    return "\n".join(_table(head, rows))


# ---------------------------------------------------------------- builders: the cpu5 sequence

CPU5 = ("cpu5-paco", "cpu5-finetune")


def _cpu5_report(name: str) -> str:
    return f"results/continual/{name}/extension.json"


def _cpu5_records(rec: Records) -> dict[str, ExtensionRecord]:
    """Both sequences' reports, by run folder name."""
    return {name: rec.extension(_cpu5_report(name)) for name in CPU5}


def _metrics(record: ExtensionRecord, rel: str) -> SequenceMetrics:
    """A sequence's Continual World metrics; a report from before they were recorded is an
    error naming it."""
    if record.metrics is None:
        raise PacoError(f"record {rel} has no metrics (written before paco extend recorded them)")
    return record.metrics


def build_cpu5_summary(rec: Records) -> str:
    """The sequence's Continual World metrics per method, from each report and the
    comparison's per-task rows (forward transfer as computed against the references then)."""
    rows = rec.rows("results/continual/comparison.csv")
    records = _cpu5_records(rec)
    tasks = list(dict.fromkeys(r["task"] for r in rows))

    def value(name: str, task: str, column: str) -> str:
        cell = next(r[column] for r in rows if r["report"] == name and r["task"] == task)
        return _f(float(cell)) if cell else ""

    def mean_ft(name: str) -> float:
        fts = [float(r["forward_transfer"]) for r in rows if r["report"] == name and r["forward_transfer"]]
        return sum(fts) / len(fts)

    metrics = {n: _metrics(records[n], _cpu5_report(n)) for n in CPU5}
    last = {n: records[n].stages[-1] for n in CPU5}
    table = [["average success after the last stage", *(_f(metrics[n].average_success) for n in CPU5)],
             ["mean forgetting", *(_f(metrics[n].mean_forgetting) for n in CPU5)],
             ["mean forward transfer over the new tasks", *(_f(mean_ft(n)) for n in CPU5)],
             ["K after the last stage", *(str(last[n].k_after) for n in CPU5)],
             ["policy floats after the last stage", *(f"{last[n].policy_floats:,}" for n in CPU5)]]
    for task in tasks:
        table.append([f"forgetting: {short_name(task)}", *(value(n, task, "forgetting") for n in CPU5)])
        if any(value(n, task, "forward_transfer") for n in CPU5):
            table.append([f"forward transfer: {short_name(task)}",
                          *(value(n, task, "forward_transfer") for n in CPU5)])
    methods = [f"`{n}` ({records[n].options['method']})" for n in CPU5]
    return "\n".join(_table(["metric", *methods], table))


def build_cpu5_stages(rec: Records) -> str:
    """Each stage of both sequences: decision, K, the new task's curve, its success after the
    stage, the old tasks' largest action change, and wall time."""
    rows = []
    for record in _cpu5_records(rec).values():
        for s in record.stages:
            rows.append([record.options["method"], short_name(s.task), s.decision,
                         f"{s.k_before} → {s.k_after}", _f(s.curve[0][1], 1),
                         _after_zero(s) or "none: held by a candidate",
                         _k(steps_to(s.curve, THRESHOLD)), _f(s.success),
                         f"{s.old_tasks.max_abs_action_diff:.3g}", f"{s.wall_time_s / 60:.1f} min"])
    head = ["method", "stage", "decision", "K", "success at 0", "success at each evaluation after 0",
            f"first ≥ {THRESHOLD:g}", "success after the stage", "max \\|Δaction\\| on old tasks",
            "wall time"]
    return "\n".join(_table(head, rows))


def build_cpu5_setup(rec: Records) -> str:
    """The sequence's setting, from its reports."""
    records = _cpu5_records(rec)
    record = records["cpu5-paco"]
    o = record.options
    base_tasks = ", ".join(short_name(t) for t in record.base_tasks)
    items = [f"base: `{_from_repo(record.base_checkpoint)}` ({base_tasks})",
             "stages, in order: " + ", ".join(short_name(t) for t in record.new_tasks),
             f"each stage: {_k(o['search_steps'] + o['grow_steps'])} env steps "
             f"(search ≤ {_k(o['search_steps'])}), "
             f"evaluated every {_k(o['eval_every'])} on {record.stages[0].episodes} episodes "
             f"({record.eval_distinct_episodes} distinct)",
             "seed per method: " + ", ".join(f"{n} {records[n].options['seed']}" for n in CPU5)]
    return "\n".join(f"- {item}" for item in items)


# ---------------------------------------------------------------- builders: baselines and the paper

def build_mtsac(rec: Records) -> str:
    """PaCo against Multi-Task SAC on the quick set: final and best success over seeds, as the
    sweep's table recorded them (its per-seed values did not survive, so no interval)."""
    rows = rec.rows("results/paco-vs-mtsac/success_table.csv")
    table = []
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = {r["step"]: r for r in rows if r["method"] == method}
        final, best = mine["final"], mine["best"]
        table.append([method, final["n_seeds"], f"{float(final['env_steps_max']):,.0f}",
                      f"{float(final['success_mean']):.1f} ± {float(final['success_std_sample']):.1f}",
                      f"{float(best['success_mean']):.1f} ± {float(best['success_std_sample']):.1f}",
                      f"{_k(float(best['env_steps_min']))}–{_k(float(best['env_steps_max']))}"])
    head = ["method", "seeds (n)", "env steps", "final success (%), mean ± sample std",
            "best evaluation (%), mean ± sample std", "best at"]
    return "\n".join(_table(head, table))


def build_paper_table6(rec: Records) -> str:
    """The paper's Table 6 (MT10, random goals): PaCo and Multi-Task SAC as published."""
    rows = [r for r in rec.rows("analysis/data/reference_results.csv")
            if r["table"] == "6" and r["method"] in ("PaCo", "Multi-Task SAC")]
    steps = sorted({int(r["total_env_steps"]) for r in rows})
    value = {(r["method"], int(r["total_env_steps"])): f"{r['success_mean']} ± {r['success_std']}"
             for r in rows}
    table = [[m, *(value.get((m, s), "") for s in steps)] for m in ("PaCo", "Multi-Task SAC")]
    return "\n".join(_table(["method (paper, Table 6, %)", *(f"{s / 1e6:g}M" for s in steps)], table))


PEER = ("results/peer-sac/drawer-open-s0-sb3.csv", "results/peer-sac/drawer-open-s0-paco.csv")


def build_peer(rec: Records) -> str:
    """paco's one-task SAC beside Stable-Baselines3's on drawer-open: success at every
    evaluation and the range of its evaluation return once both sit on the plateau."""
    table = []
    for rel in PEER:
        rows = rec.rows(rel)
        success = " ".join(f"{float(r['success']):.1f}" for r in rows)
        half = rows[len(rows) // 3:]
        returns = [float(r["mean_return"]) for r in half]
        table.append([rows[0]["learner"], f"{rows[0]['episodes']} ({rows[0]['distinct']} distinct)",
                      f"{_k(float(rows[0]['env_steps']))}–{_k(float(rows[-1]['env_steps']))}", success,
                      f"{min(returns):,.0f}–{max(returns):,.0f} (from {_k(float(half[0]['env_steps']))})"])
    head = ["learner", "episodes per evaluation", "evaluations", "success at each evaluation",
            "evaluation return per episode"]
    return "\n".join(_table(head, table))


# ---------------------------------------------------------------- the page

Builder = Callable[[Records], str]
STUDIES = {
    "drawer-close": "results/transfer/study-drawer-close/runs",
    "window-open": "results/transfer/study-window-open/runs",
    "growth": "results/growth/runs",
}
# ---------------------------------------------------------------- builders: the extension benchmark

BENCHMARK = "results/benchmark"


def _benchmark(rec: Records) -> tuple[dict, Summary]:
    study = rec.json(f"{BENCHMARK}/tasks.json")
    return study, summarize(study, rec.path(f"{BENCHMARK}/runs"))


def build_benchmark_setup(rec: Records) -> str:
    """The benchmark as fixed in tasks.json, and how many of its runs have records."""
    study, summary = _benchmark(rec)
    b = study["budget"]
    planned = len(study["seeds"]) * len(study["tasks"])
    done = {side: sum(len(r.sides[m].seeds) for r in summary.tasks if m in r.sides)
            for side, m in (("extension", "paco"), ("fine-tuning", "finetune"))}
    done["reference"] = sum(len(r.reference_seeds) for r in summary.tasks)
    items = [
        f"base: the shipped `{study['base']}` ({', '.join(short_name(t) for t in study['base_tasks'])})",
        f"tasks: {len(study['tasks'])} drawn with seed {study['seed']} by `{study['rule']}`, "
        "leaving out the base's tasks and the four the default recipe was chosen on ("
        + ", ".join(short_name(t) for t in study["tuning_tasks"]) + ")",
        f"budget: {_k(b['steps'])} env steps per task (search ≤ {_k(b['search_steps'])}, "
        f"then growth), evaluated every {_k(b['eval_every'])} on {b['eval_episodes']} planned "
        "episodes",
        "seeds: " + ", ".join(map(str, study["seeds"])) + " per side; forward transfer against the "
        "mean of the task's reference seeds",
        "runs with records: " + ", ".join(f"{side} {n} of {planned}" for side, n in done.items())
        + f"; tasks with every run: {summary.complete} of {len(study['tasks'])}",
    ]
    return "\n".join(f"- {item}" for item in items)


def _ft_cell(side: Side | None) -> str:
    if side is None:
        return "not run yet"
    values = [v for v in side.forward_transfer if v is not None]
    return _interval(values) if values else "n/a"


def _first(values: list[int | None]) -> str:
    return ", ".join(_k(v) for v in values) or "–"


def _finals(values: list[float]) -> str:
    return " ".join(f"{v:.1f}" for v in values) or "–"


def build_benchmark_tasks(rec: Records) -> str:
    """Per task: forward transfer of each method (mean, 95 % interval, n), first ≥ 0.8 and
    final success per seed for every side, K after the stage, and the old tasks' drift."""
    _, summary = _benchmark(rec)
    rows = []
    for r in summary.tasks:
        paco, tune = r.sides.get("paco"), r.sides.get("finetune")
        rows.append([short_name(r.task), _ft_cell(paco), _ft_cell(tune),
                     " / ".join(_first(x.first_success) if x else "–" for x in (paco, tune))
                     + f" / {_first(r.reference_first_success)}",
                     " / ".join(_finals(x.final_success) if x else "–" for x in (paco, tune))
                     + f" / {_finals(r.reference_final_success)}",
                     ", ".join(map(str, paco.k_after)) if paco else "–",
                     f"{max(paco.max_action_diff):g}" if paco else "–"])
    head = ["task", "FT, paco extend [95 % CI]", "FT, fine-tuning [95 % CI]",
            f"first ≥ {THRESHOLD:g} per seed: paco / fine-tuning / scratch",
            "final success per seed: paco / fine-tuning / scratch", "K after (paco)",
            "max \\|Δaction\\| on old tasks (paco)"]
    return "\n".join(_table(head, rows))


def build_benchmark_aggregate(rec: Records) -> str:
    """Over the benchmark: the IQM of forward transfer over every task × seed run with its
    stratified bootstrap interval, and the fraction of runs above 0, for each method."""
    _, summary = _benchmark(rec)
    rows = []
    for method, label in (("paco", "`paco extend` (default recipe)"), ("finetune", "fine-tuning")):
        tasks = sum(method in r.sides for r in summary.tasks)
        iqm = summary.forward_transfer_iqm[method]
        rows.append([label, f"{iqm.format().replace('-', '−')}, {tasks} tasks",
                     summary.positive_fraction[method].format()])
    return "\n".join(_table(["method", "FT: IQM over task × seed runs [95 % CI]",
                              "fraction of runs with FT > 0 [95 % Wilson CI]"], rows))


BUILDERS: dict[str, Builder] = {
    "software": build_software,
    "transfer-base": build_transfer_base,
    "transfer-run": build_transfer_run,
    "transfer-seed1": build_transfer_seed1,
    "mtsac": build_mtsac,
    "paper-table6": build_paper_table6,
    "peer": build_peer,
    "cpu5-setup": build_cpu5_setup,
    "cpu5-summary": build_cpu5_summary,
    "cpu5-stages": build_cpu5_stages,
    "benchmark-setup": build_benchmark_setup,
    "benchmark-tasks": build_benchmark_tasks,
    "benchmark-aggregate": build_benchmark_aggregate,
}
for _prefix, _rel in STUDIES.items():
    for _suffix, _build in (("setup", build_study_setup), ("runs", build_extension_runs),
                            ("references", build_references), ("summary", build_recipe_summary)):
        BUILDERS[f"{_prefix}-{_suffix}"] = partial(_build, rel=_rel)


def build(name: str, rec: Records) -> str:
    """One block's body; a missing record names the block and the record."""
    try:
        return BUILDERS[name](rec)
    except PacoError as e:
        raise PacoError(f"report block {name}: {e}") from None


def rebuild(text: str, rec: Records) -> tuple[str, list[str]]:
    """The page with every block rebuilt, and the names of the blocks whose body changed."""
    lines = text.splitlines(keepends=True)
    out, changed, at = [], [], 0
    for block in find_blocks(lines):
        body = build(block.name, rec).rstrip("\n") + "\n"
        out += lines[at:block.start]
        if "".join(lines[block.start:block.end]) != body:
            changed.append(block.name)
        out.append(body)
        at = block.end
    out += lines[at:]
    return "".join(out), changed


def write_atomic(path: Path, text: str) -> None:
    """Replace ``path`` with ``text`` in one step (a temporary file beside it, then rename)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def run(page: Path | None = None, root: Path = ROOT, check: bool = False) -> int:
    """Rewrite the page's blocks in place, or with ``check`` print one line per block that
    differs from its records and return 2 (0 when all match)."""
    page = page if page is not None else root / PAGE
    try:
        text = page.read_text()
    except OSError as e:
        raise PacoError(f"cannot read the report page {page}: {e.strerror}") from None
    rebuilt, changed = rebuild(text, Records(root))
    if check:
        for name in changed:
            print(f"{page}: block {name} differs from its records (rebuild with paco analyze --report)")
        return 2 if changed else 0
    if changed:
        write_atomic(page, rebuilt)
    print(f"{page}: {len(changed)} block(s) rewritten" + (f" ({', '.join(changed)})" if changed else ""))
    return 0
