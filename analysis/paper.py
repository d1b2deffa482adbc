"""The paper's own figures and tables, redrawn from its published numbers (``analysis/data``).

Figure 8(b) is the PCA of Figure 7's matrix, Figure 7 is that matrix, Table 6 becomes its
published points against env steps (markers with error bars, no lines between them), and
Tables 4, 5, 6 (and the hyper-parameters of Tables 7 and 8) become Markdown and LaTeX. The
numbers are the paper's, measured on Meta-World V2.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
from matplotlib.ticker import NullLocator
from matplotlib.transforms import ScaledTranslation

from analysis import curves, heatmap, pca, style
from analysis.loader import paper_composition, paper_hyperparameters, paper_results
from analysis.tables import LATEX_PREAMBLE, cell, latex_grid, markdown_grid

_TITLES = {
    4: "Table 4: Meta-World V2 MT10, fixed goals (MT10-fixed)",
    5: "Table 5: Meta-World V2 MT50, random goals (MT50-rand), 100M env steps",
    6: "Table 6: Meta-World V2 MT10, random goals (MT10-rand), by total env steps",
}
_NOTE = "Success rate (%), mean ± std as published (10 seeds)."


def table_grid(results: pd.DataFrame, table: int) -> tuple[list[str], list[list[str]]]:
    """Header and rows of Table 4, 5 or 6; Table 6 has one column per env-step count."""
    rows = results[results["table"] == table]
    methods = list(dict.fromkeys(rows["method"]))
    if table != 6:
        body = [[m, cell(*rows[rows["method"] == m][["success_mean", "success_std"]].iloc[0])]
                for m in methods]
        return ["Method", "Success rate (%)"], body
    steps = sorted(rows["total_env_steps"].dropna().unique())
    body = []
    for m in methods:
        mine = rows[rows["method"] == m].set_index("total_env_steps")
        body.append([m] + [cell(*mine.loc[s, ["success_mean", "success_std"]]) if s in mine.index
                           else "–" for s in steps])
    return ["Method"] + [style.format_steps(s) for s in steps], body


def write_tables(out: Path) -> list[Path]:
    """``table4``, ``table5``, ``table6`` and ``hyperparameters`` as ``.md`` and ``.tex``."""
    results = paper_results()
    paths = []
    for table, title in _TITLES.items():
        header, body = table_grid(results, table)
        md, tex = out / f"table{table}.md", out / f"table{table}.tex"
        md.write_text("\n".join([f"## {title}", "", _NOTE, "", *markdown_grid(header, body)]) + "\n")
        tex.write_text(f"{LATEX_PREAMBLE}\n\n{latex_grid(header, body, f'{title}. {_NOTE}')}\n")
        paths += [md, tex]
    hyper = paper_hyperparameters()
    header = ["Table", "Hyper-parameter", "Value"]
    body = hyper[["table", "name", "value"]].to_numpy().tolist()
    md, tex = out / "hyperparameters.md", out / "hyperparameters.tex"
    md.write_text("\n".join(["## Tables 7 and 8: hyper-parameters (MT10-rand)", "",
                             *markdown_grid(header, body)]) + "\n")
    tex.write_text(f"{LATEX_PREAMBLE}\n\n"
                   f"{latex_grid(header, body, 'Tables 7 and 8: hyper-parameters (MT10-rand).')}\n")
    return [*paths, md, tex]


TABLE6_NOTE = ("Only the published points are drawn: the paper gives no values between them. "
               "Each method's points are nudged sideways so that their error bars stay apart.")
"""The caption under the Table 6 figure."""


def table6_curves(stem: Path) -> list[Path]:
    """Table 6 as success against total env steps: one marker per published value, with its
    ± std as an error bar. No lines join the points, since the paper gives no values between
    them (PaCo is published at 1M, 10M and 20M only)."""
    rows = paper_results()
    rows = rows[rows["table"] == 6]
    methods = list(dict.fromkeys(rows["method"]))
    fig, ax = style.new_figure(7.6, 4.4)
    for i, method in enumerate(methods):
        mine = rows[rows["method"] == method].sort_values("total_env_steps")
        nudge = ScaledTranslation((i - (len(methods) - 1) / 2) * 0.035, 0, fig.dpi_scale_trans)
        ax.errorbar(mine["total_env_steps"].to_numpy(dtype=float),
                    mine["success_mean"].to_numpy(dtype=float),
                    yerr=mine["success_std"].to_numpy(dtype=float), label=method,
                    color=style.OKABE_ITO[i % len(style.OKABE_ITO)],
                    marker=style.MARKERS[i % len(style.MARKERS)], markersize=5, linestyle="none",
                    elinewidth=1.0, capsize=2, transform=ax.transData + nudge)
    steps = sorted(rows["total_env_steps"].dropna().unique().astype(float))
    ax.set_xscale("log")  # 1M, 2M, 3M apart as well as 10M, 15M, 20M
    ax.set_xlim(steps[0] / 1.25, steps[-1] * 1.25)  # room for the nudged points
    ax.set_xticks(steps)
    ax.xaxis.set_minor_locator(NullLocator())
    curves.finish(ax, "Table 6 (paper): MT10-rand, mean ± std over 10 seeds", legend=False)
    ax.set_xlabel("total env steps (log scale)")
    ax.grid(False, axis="x")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.supxlabel(TABLE6_NOTE, fontsize=8, color="0.35")
    return style.save(fig, stem)


def write(out: Path) -> list[Path]:
    """Every paper view into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    tasks, w = paper_composition()
    return [
        *pca.plot(tasks, w, out / "fig8b_pca", "Figure 8(b) (paper): PCA of W, MT10-fixed"),
        *heatmap.plot(tasks, w, out / "fig7_heatmap", "Figure 7 (paper): W, MT10-fixed"),
        *table6_curves(out / "table6_curves"),
        *write_tables(out),
    ]

