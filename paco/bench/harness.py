"""The ``paco bench`` command: its flags, the run over the chosen cases, the case's targets and
conditions added to its result, and the table (or JSON list) printed at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from paco.bench.collect import bench_collect
from paco.bench.common import SIZES
from paco.bench.layer import bench_layer
from paco.bench.train import bench_train
from paco.bench.trained import bench_trained
from paco.bench.update import bench_update
from paco.counts import count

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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``paco bench`` flags (no heavy imports here)."""
    parser.add_argument("--case", action="append", choices=CASES,
                        help="case to run (repeatable; default: all)")
    parser.add_argument("--size", choices=list(SIZES), default="quick",
                        help="paper (MT10 widths), quick (the quick preset) or tiny (seconds, "
                             "for tests); default quick")
    parser.add_argument("--repeats", type=count,
                        help="timed rounds per case, or short runs for the train case "
                             "(at most 3) (default: 10, tiny: 3)")
    parser.add_argument("--warmup", type=count, default=3,
                        help="untimed iterations of each side first; default 3")
    parser.add_argument("--json", action="store_true",
                        help="print a JSON list, one object per case, instead of a table")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda; default auto")
    parser.add_argument("--threads", type=count, help="torch CPU threads (default: torch's)")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the networks of both sides (layer and update cases)")
    parser.add_argument("--cuda-graph", action="store_true",
                        help="update case: replay both updates as captured CUDA graphs (CUDA)")
    parser.add_argument("--checkpoint", type=Path,
                        help="trained case: a run folder or checkpoint whose agent to time "
                             "(default: a fresh agent aged as training ages it)")
    parser.add_argument("--vector-strategy", choices=["sync", "async"],
                        help="collect and train: sync or async vector envs (default: preset's)")
    parser.add_argument("--no-tensorboard", action="store_true",
                        help="train: run without the TensorBoard training curves")


def run(args: argparse.Namespace) -> int:
    """Run the chosen cases and print their table (or JSON)."""
    import torch

    from paco.errors import PacoError
    from paco.train import resolve_device

    if args.repeats is None:
        args.repeats = 3 if args.size == "tiny" else 10
    if args.repeats < 1 or args.warmup < 0:
        raise PacoError("--repeats must be >= 1 and --warmup >= 0")
    if args.threads is not None:
        if args.threads < 1:
            raise PacoError("--threads must be >= 1")
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    if args.cuda_graph and device.type != "cuda":
        raise PacoError("--cuda-graph needs a CUDA device (--device cuda)")
    results = []
    for case in dict.fromkeys(args.case or CASES):
        print(f"paco bench: {case} ({args.size}, {device})...", file=sys.stderr)
        result = CASE_FUNCTIONS[case](args, device)
        results.append(_finish(case, args, device, result))
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print(format_table(results))
    return 0


def _finish(case: str, args: argparse.Namespace, device: Any, result: dict[str, Any]
            ) -> dict[str, Any]:
    """The case's JSON object: medians, ratios, targets, and the conditions it ran under."""
    import torch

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
    threads = results[0]["threads"] if results else "?"
    lines.append(f"({threads} torch threads; 1-min load average {os.getloadavg()[0]:.1f}; "
                 "ratios are medians of per-round ratios)")
    return "\n".join(lines)
