"""The quick-size update with the twin critics side by side (`paco.pair.in_pair`): this
process held to one CPU, then free on two, interleaved in rounds, in one process.

    python results/speed/pair_update.py [--rounds 5] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from paco.bench.common import make_agent, random_batch, size_config
from paco.provenance import versions


def median_update_ms(agent, batch, updates: int = 200) -> float:
    for _ in range(20):
        agent.update(batch)
    times = []
    for _ in range(updates):
        start = time.perf_counter()
        agent.update(batch)
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--json")
    args = parser.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    cfg = size_config("quick")
    agent = make_agent(cfg, "paco", torch.device("cpu"))
    batch = random_batch(agent.num_tasks, cfg.agent.batch_size // agent.num_tasks)
    sides: dict[str, list[float]] = {"one_cpu": [], "two_cpus": []}
    for r in range(args.rounds):
        for side in list(sides)[:: 1 if r % 2 == 0 else -1]:
            os.sched_setaffinity(0, cpus[:1] if side == "one_cpu" else cpus)
            sides[side].append(median_update_ms(agent, batch))
    os.sched_setaffinity(0, cpus)
    ratios = [a / b for a, b in zip(sides["one_cpu"], sides["two_cpus"], strict=True)]
    out = {"update_ms": sides, "speedup_per_round": ratios,
           "median_speedup": statistics.median(ratios), "cpus": len(cpus),
           "size": "quick", "cpu": versions()["cpu"], "torch": torch.__version__}
    print(json.dumps(out, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
