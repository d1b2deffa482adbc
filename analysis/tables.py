"""Success rates over seeds (Table 6 style), with the paper's numbers beside matching rows.

A table holds runs of one setting (task set and goal setting) only; runs of several settings
give one table each. Rows are methods (``--variant`` and K); columns are any ``--at-steps``,
the final evaluation, and each run's best evaluation. Cells are percent, mean ± the *sample*
standard deviation (ddof = 1) over seeds, since the seeds are a sample of all seeds one
could run.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from analysis.loader import METHOD_NAMES, Run, Setting, group_runs, paper_results
from analysis.style import format_steps
from paco.config import flatten, to_dict
from paco.counts import count
from paco.errors import PacoError
from paco.evaluate import distinct_episodes

STD_KIND = "sample standard deviation (ddof=1)"
FINAL = "final"
BEST = "best"
"""The step column of each run's best evaluation (the highest mean success, the first of
equals), as `paco train` keeps it in ``checkpoints/best.ckpt``."""
LATEX_PREAMBLE = "% needs \\usepackage{booktabs}"
_IGNORED_KEYS = {"seed", "device", "save_buffer", "env.vector_strategy"}


def parse_steps(text: str | None) -> list[int]:
    """``"1e6,2e6"`` -> ``[1000000, 2000000]``."""
    if not text:
        return []
    try:
        steps = [count(s) for s in text.split(",") if s.strip()]
    except ValueError:
        steps = []
    if not steps or any(s <= 0 for s in steps):
        raise PacoError(f"--at-steps expects positive whole env steps such as 1e6,2e6, got {text!r}")
    return sorted(set(steps))


def success_at(run: Run, step: int | str | None) -> tuple[float, int] | None:
    """(mean success in %, env steps) of the evaluation nearest ``step`` (None: the last one;
    `BEST`: the best one).

    A run has no value at ``step`` if it stopped before it, or if its nearest evaluation is
    more than half an evaluation interval (``eval_every / 2``) away.
    """
    m = run.metrics
    if step is None:
        row = m.iloc[-1]
    elif step == BEST:
        row = m.loc[m["mean_success"].idxmax()]
    else:
        row = m.loc[(m["env_steps"] - step).abs().idxmin()]
        off = abs(int(row["env_steps"]) - step)
        if run.final_env_steps < step or off > run.config.eval_every / 2:
            return None
    return 100.0 * float(row["mean_success"]), int(row["env_steps"])


def method_rows(runs: list[Run]) -> dict[tuple[str, int | None], list[Run]]:
    """Runs by (method, K), in the paper's method order, then by K."""
    order = list(METHOD_NAMES.values())
    rows: dict[tuple[str, int | None], list[Run]] = {}
    for run in runs:
        rows.setdefault((run.method, run.num_groups), []).append(run)

    def rank(key: tuple[str, int | None]) -> tuple[int, str, int]:
        method, k = key
        return (order.index(method) if method in order else len(order)), method, k or 0

    return {key: rows[key] for key in sorted(rows, key=rank)}


def paper_row(paper: pd.DataFrame, setting: Setting, method: str, step: int | None) -> Any:
    """The paper's row for this setting, method and step (its last step for ``final``), or None.

    ``PaCo`` also matches the paper's ``PaCo (K=20)``.
    """
    rows = paper[(paper["benchmark"] == setting.benchmark)
                 & (paper["goal_setting"] == setting.goals)
                 & ((paper["method"] == method) | paper["method"].str.startswith(f"{method} ("))]
    if step == BEST:
        return None  # the paper reports final numbers only
    if step is None:
        timed = rows.dropna(subset=["total_env_steps"])
        rows = timed.nlargest(1, "total_env_steps") if len(timed) else rows
    else:
        rows = rows[rows["total_env_steps"] == step]
    return None if rows.empty else rows.iloc[0]


def summarise(runs: list[Run], at_steps: list[int]) -> pd.DataFrame:
    """One row per (setting, method, K, step): seeds, mean, sample std, and the paper's value."""
    paper = paper_results()
    records = []
    for setting, group in group_runs(runs).items():
        for (method, k), members in method_rows(group).items():
            _note_differences(setting, method, members)
            for step in [*at_steps, None, BEST]:
                found = [(r, v) for r in members if (v := success_at(r, step)) is not None]
                values = np.array([v[0] for _, v in found])
                used = [v[1] for _, v in found]
                match = paper_row(paper, setting, method, step)
                records.append({
                    "setting": setting.label,
                    "benchmark": setting.benchmark,
                    "goals": setting.goals,
                    "method": method,
                    "num_groups": k,
                    "step": FINAL if step is None else str(step),  # BEST is "best"
                    "n_seeds": len(values),
                    "eval_episodes": members[0].config.eval_episodes,
                    "distinct_episodes": distinct_episodes(
                        members[0].config.eval_episodes, members[0].config.env.goals,
                        members[0].config.eval_init_noise),
                    "seeds": " ".join(str(r.seed) for r, _ in found),
                    "success_mean": float(values.mean()) if len(values) else np.nan,
                    "success_std": float(values.std(ddof=1)) if len(values) > 1 else np.nan,
                    "env_steps_min": min(used) if used else None,
                    "env_steps_max": max(used) if used else None,
                    "paper_table": None if match is None else int(match["table"]),
                    "paper_method": None if match is None else match["method"],
                    "paper_env_steps": None if match is None else match["total_env_steps"],
                    "paper_mean": np.nan if match is None else float(match["success_mean"]),
                    "paper_std": np.nan if match is None else float(match["success_std"]),
                })
    df = pd.DataFrame.from_records(records)
    for col in ("num_groups", "env_steps_min", "env_steps_max", "paper_table", "paper_env_steps"):
        df[col] = df[col].astype("Int64")
    return df


def _note_differences(setting: Setting, method: str, runs: list[Run]) -> None:
    """Say when runs averaged as seeds differ in more than their seed."""
    configs = [flatten(to_dict(r.config)) for r in runs]
    keys = sorted(k for k in configs[0] if k not in _IGNORED_KEYS
                  and any(c.get(k) != configs[0][k] for c in configs[1:]))
    if keys:
        print(f"note: {setting.label}, {method}: the runs averaged as seeds also differ in "
              f"{', '.join(keys)}", file=sys.stderr)


def cell(mean: float, std: float) -> str:
    """``"31.2 ± 4.0"``; a lone seed has no std, a missing value is ``–``."""
    if np.isnan(mean):
        return "–"
    return f"{mean:.1f}" if np.isnan(std) else f"{mean:.1f} ± {std:.1f}"


def _columns(df: pd.DataFrame) -> list[tuple[str, str]]:
    """(step value, header) for each step column of one setting."""
    out = []
    for step in dict.fromkeys(df["step"]):
        part = df[df["step"] == step]
        if step in (FINAL, BEST):
            lo, hi = part["env_steps_min"].min(), part["env_steps_max"].max()
            span = format_steps(lo) if lo == hi else f"{format_steps(lo)}–{format_steps(hi)}"
            out.append((step, f"final ({span})" if step == FINAL else f"best (at {span})"))
        else:  # the nearest evaluation stands in for the asked step; say so when it differs
            lo, hi = part["env_steps_min"].min(), part["env_steps_max"].max()
            label = format_steps(int(step))
            if not (pd.isna(lo) or lo == hi == int(step)):
                used = format_steps(lo) if lo == hi else f"{format_steps(lo)}–{format_steps(hi)}"
                label += f" (at {used})"
            out.append((step, label))
    return out


def grid(df: pd.DataFrame) -> tuple[list[str], list[list[str]], list[str]]:
    """Header, body rows and footnotes of one setting's table, as text cells.

    The paper's columns are left out when the paper has no number for any of the rows.
    """
    columns = _columns(df)
    with_paper = bool(df["paper_mean"].notna().any())
    header = ["Method", "K", "Seeds"]
    for step, label in columns:
        paper_column = with_paper and step != BEST
        header += [label, f"paper {label.split(' ')[0]}"] if paper_column else [label]
    body = []
    notes = [] if with_paper else ["The paper reports no numbers for this setting."]
    for (method, k), part in df.groupby(["method", "num_groups"], sort=False, dropna=False):
        seeds = int(part["n_seeds"].max())
        row = [str(method), "–" if pd.isna(k) else str(k), str(seeds)]
        for step, _ in columns:
            r = part[part["step"] == step].iloc[0]
            fewer = 0 < r["n_seeds"] < seeds  # some seeds stopped before this step
            row.append(cell(r["success_mean"], r["success_std"])
                       + (f" (n={r['n_seeds']})" if fewer else ""))
            if with_paper and step != BEST:
                row.append(cell(r["paper_mean"], r["paper_std"]))
            if step == FINAL and not pd.isna(r["paper_table"]):
                at = r["paper_env_steps"]
                where = "" if pd.isna(at) else f", {format_steps(at)} env steps"
                notes.append(f"Paper final for {method}: {r['paper_method']}, "
                             f"Table {r['paper_table']}{where}.")
        body.append(row)
    return header, body, notes


def caption(df: pd.DataFrame) -> str:
    """What the numbers of one setting's table are."""
    runs = int(df[df["step"] == FINAL]["n_seeds"].sum())
    episodes, distinct = int(df["eval_episodes"].min()), int(df["distinct_episodes"].min())
    behind = f"each evaluation {episodes} episodes per task, {distinct} distinct"
    if distinct == 1 and episodes > 1:
        behind += " (a deterministic policy on a fixed goal repeats one episode)"
    return (f"Success rate (%) of {runs} run{'s' if runs != 1 else ''} ({behind}): mean ± {STD_KIND} "
            "over seeds; a value without ± comes from one seed, and (n=N) marks a value over "
            "fewer seeds than its row's. A step column uses each run's nearest evaluation "
            "(shown in brackets when it is not the step itself); 'best' is each run's best "
            "evaluation (brackets: where the runs had it). 'paper': the PaCo paper's "
            "numbers as published (Meta-World V2, 10 seeds).")


def markdown_grid(header: list[str], body: list[list[str]]) -> list[str]:
    """A Markdown table's lines: the first column left-aligned, the rest right-aligned."""
    lines = ["| " + " | ".join(header) + " |",
             "|" + "|".join([":---"] + ["---:"] * (len(header) - 1)) + "|"]
    return lines + ["| " + " | ".join(row) + " |" for row in body]


def to_markdown(df: pd.DataFrame) -> str:
    """All settings' tables as Markdown, one section each."""
    parts = []
    for setting, part in df.groupby("setting", sort=False):
        header, body, notes = grid(part)
        lines = [f"## {setting}", "", caption(part), "", *markdown_grid(header, body)]
        if notes:
            lines += [""] + [f"- {n}" for n in notes]
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def latex_escape(text: str) -> str:
    for char, repl in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"),
                       ("#", r"\#"), ("±", r"$\pm$"), ("–", "--")):
        text = text.replace(char, repl)
    return text


def latex_grid(header: list[str], body: list[list[str]], text: str) -> str:
    """A LaTeX ``table`` environment with booktabs rules and ``text`` as its caption."""
    lines = [r"\begin{table}[t]", r"\centering", r"\caption{" + latex_escape(text) + "}",
             r"\begin{tabular}{l" + "r" * (len(header) - 1) + "}", r"\toprule",
             " & ".join(map(latex_escape, header)) + r" \\", r"\midrule"]
    lines += [" & ".join(map(latex_escape, row)) + r" \\" for row in body]
    return "\n".join([*lines, r"\bottomrule", r"\end{tabular}", r"\end{table}"])


def to_latex(df: pd.DataFrame) -> str:
    """All settings' tables as LaTeX ``table`` environments (needs the booktabs package)."""
    parts = [LATEX_PREAMBLE]
    for _, part in df.groupby("setting", sort=False):
        header, body, notes = grid(part)
        text = " ".join([f"{part['setting'].iloc[0]}.", caption(part), *notes])
        parts.append(latex_grid(header, body, text))
    return "\n\n".join(parts) + "\n"


def write(runs: list[Run], out: Path, at_steps: list[int]) -> list[Path]:
    """``success_table.{md,tex,csv}`` in ``out``; runs of several settings give one table each."""
    df = summarise(runs, at_steps)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "success_table.md", out / "success_table.tex", out / "success_table.csv"]
    paths[0].write_text(to_markdown(df))
    paths[1].write_text(to_latex(df))
    df.rename(columns={"success_std": "success_std_sample"}).to_csv(paths[2], index=False)
    return paths
