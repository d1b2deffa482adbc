"""Two short quick runs at once on a 2-core machine, as a user running two trainings does:
in turn with sync envs, then overlapped with the worker env process, alternated over rounds.
Prints each pair's env steps/s. What the defaults cost where no core is spare.

    python results/speed/two_runs_at_once.py [--rounds 2] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

from paco.bench.common import size_config
from paco.bench.train import child_run_on, short_run_config
from paco.provenance import versions

SIDES = {"in_turn_sync": ("sync", False), "overlap_worker": ("worker", True)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--json")
    args = parser.parse_args()
    base = short_run_config(size_config("quick"), "quick", "cpu", tensorboard=False)
    cpus = sorted(os.sched_getaffinity(0))
    speeds: dict[str, list[float]] = {side: [] for side in SIDES}
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(2) as pool:
        for r in range(args.rounds):
            for side in list(SIDES)[:: 1 if r % 2 == 0 else -1]:
                strategy, overlap = SIDES[side]
                cfg = replace(base, overlap_collection=overlap,
                              env=replace(base.env, vector_strategy=strategy))
                runs = [pool.submit(child_run_on, cfg, Path(tmp) / f"{side}{r}{i}", cpus)
                        for i in range(2)]
                speeds[side] += [run.result()["env_steps_per_s"] for run in runs]
    out = {"env_steps_per_s": speeds,
           "median": {side: statistics.median(v) for side, v in speeds.items()},
           "cpus": len(cpus), "cpu": versions()["cpu"], "runs_at_once": 2}
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
