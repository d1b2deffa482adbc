"""Success and evaluation return against env steps for the learners of `peer_sac.py`'s CSVs.

    python results/peer-sac/plot.py results/peer-sac/drawer-open-s0-*.csv \\
        --out results/peer-sac/drawer-open-s0.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd
from matplotlib.ticker import FuncFormatter

from analysis import style


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("csv", type=Path, nargs="+")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--title", default="")
    a = p.parse_args()
    rows = pd.concat([pd.read_csv(f) for f in a.csv], ignore_index=True)
    fig, (left, right) = style.new_panels(2, 4.2, 3.0)
    for i, (learner, part) in enumerate(rows.groupby("learner", sort=True)):
        part = part.sort_values("env_steps")
        colour = style.OKABE_ITO[i]
        left.plot(part["env_steps"], 100 * part["success"], marker="o", markersize=3,
                  color=colour, label=learner)
        right.plot(part["env_steps"], part["mean_return"], marker="o", markersize=3,
                   color=colour, label=learner)
    left.set_ylim(-5, 105)
    left.set_ylabel("success (%)")
    right.set_ylabel("evaluation return per episode")
    for ax in (left, right):
        ax.set_xlabel("env steps")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: style.format_steps(x)))
        ax.grid(alpha=0.3)
        ax.legend(frameon=False)
    fig.suptitle(a.title or ", ".join(f.stem for f in a.csv), fontsize="medium")
    for path in style.save(fig, a.out.with_suffix("")):
        print(path)


if __name__ == "__main__":
    main()
