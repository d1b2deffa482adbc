"""The paper's own figures and tables, redrawn from its published numbers (``analysis/data``).

Figure 8(b) is the PCA of Figure 7's matrix, Figure 7 is that matrix, Table 6 becomes learning
curves, and Tables 4, 5, 6 (and the hyper-parameters of Tables 7 and 8) become Markdown and
LaTeX. The numbers are the paper's, measured on Meta-World V2.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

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


def table6_curves(stem: Path) -> list[Path]:
    """Table 6 as success against total env steps, one line per method, ± std bands."""
    rows = paper_results()
    rows = rows[rows["table"] == 6]
    fig, ax = style.new_figure(6.8, 4.4)
    for i, method in enumerate(dict.fromkeys(rows["method"])):
        mine = rows[rows["method"] == method].sort_values("total_env_steps")
        curves.draw(ax, mine["total_env_steps"].to_numpy(dtype=float),
                    mine["success_mean"].to_numpy(dtype=float),
                    mine["success_std"].to_numpy(dtype=float), method, i, band_alpha=0.1)
    curves.finish(ax, "Table 6 (paper): MT10-rand, mean ± std over 10 seeds")
    ax.legend(loc="lower right", frameon=False, ncol=2)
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

