"""The run over the chosen cases of ``paco bench`` (`paco.commands.bench` holds its options): each
case's result with its targets and the conditions it ran under, and the table printed at the end.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from typing import Any

import torch

from paco.bench.collect import bench_collect
from paco.bench.layer import bench_layer
from paco.bench.train import bench_train, core_lines
from paco.bench.trained import bench_trained
from paco.bench.update import bench_update

CASE_FUNCTIONS: dict[str, Callable[[argparse.Namespace, Any], dict[str, Any]]] = {
    "layer": bench_layer,
    "update": bench_update,
    "collect": bench_collect,
    "train": bench_train,
    "trained": bench_trained,
}
CASES = tuple(CASE_FUNCTIONS)
TARGETS: dict[str, dict[str, tuple[str, float]]] = {
    "layer": {"ratio": ("<=", 1.15), "ratio_per_sample": (">=", 3.0)},
    "update": {"ratio": ("<=", 1.2)},
    "collect": {"ratio": (">=", 0.85)},
    "train": {},
    "trained": {"ratio": ("<=", 1.05)},
}


def run_cases(args: argparse.Namespace, device: torch.device) -> list[dict[str, Any]]:
    """The result of each case in ``--case`` (each once, in the order given; default: every case)
    on ``device``, each announced on stderr as it starts."""
    results = []
    for case in dict.fromkeys(args.case or CASES):
        print(f"paco bench: {case} ({args.size}, {device})...", file=sys.stderr)
        result = CASE_FUNCTIONS[case](args, device)
        results.append(_finish(case, args, device, result))
    return results


def _finish(case: str, args: argparse.Namespace, device: Any, result: dict[str, Any]
            ) -> dict[str, Any]:
    """The case's JSON object: medians, ratios, targets, and the conditions it ran under."""
    out: dict[str, Any] = {"case": case, "size": args.size, "device": str(device)}
    out |= result
    met = {}
    for key, (op, bound) in TARGETS[case].items():
        met[key] = out[key] <= bound if op == "<=" else out[key] >= bound
    out["targets"] = {k: f"{op} {bound:g}" for k, (op, bound) in TARGETS[case].items()}
    out["met"] = met
    out["repeats"] = args.repeats
    out["compile"] = bool(args.compile)
    out["threads"] = torch.get_num_threads()
    out["load_avg_1min"] = os.getloadavg()[0]
    out["torch"] = torch.__version__
    return out


def format_table(results: list[dict[str, Any]]) -> str:
    """One line per side of each case: median wall and CPU time; the case's ratios, targets."""
    lines = [f"{'case':<8} {'size':<6} {'side':<18} {'wall ms':>9} {'cpu ms':>9}  ratios"]
    for r in results:
        ratios = []
        for key in ("ratio", "ratio_per_sample", "ratio_mtsac", "ratio_no_flush"):
            if key not in r:
                continue
            text = f"{key}={r[key]:.3f}"
            if r.get(f"cpu_{key}") is not None:
                text += f" (cpu {r[f'cpu_{key}']:.3f})"
            if key in r["targets"]:
                text += f" target {r['targets'][key]}: {'met' if r['met'][key] else 'NOT met'}"
            ratios.append(text)
        cpu = r.get("median_cpu_ms") or {}
        for i, (side, ms) in enumerate(r["median_ms"].items()):
            head = f"{r['case']:<8} {r['size']:<6}" if i == 0 else " " * 15
            cpu_ms = f"{cpu[side]:9.3f}" if side in cpu else f"{'':9}"
            lines.append(f"{head} {side:<18} {ms:9.3f} {cpu_ms}  {'; '.join(ratios) if i == 0 else ''}")
        if r["case"] == "train":
            share = ", ".join(f"{p} {v:.0%}" for p, v in r["share"].items())
            lines.append(f"{'':15} {r['env_steps_per_s']:.0f} env steps/s "
                         f"(raw {r['raw_env_steps_per_s']:.0f}); wall time: {share}")
            lines.append(f"{'':15} projected full {r['shape']['preset']} run: "
                         f"{r['projected_full_run_hours']:.1f} h")
            lines += core_lines(r)
    threads = results[0]["threads"] if results else "?"
    lines.append(f"({threads} torch threads; 1-min load average {os.getloadavg()[0]:.1f}; "
                 "ratios are medians of per-round ratios)")
    return "\n".join(lines)
