"""Shares of a training loop's py-spy samples per phase, from ``py-spy record --format raw``
files: all samples, and (``--gil``) those where the thread held the GIL. Usage::

    python results/speed/spy_shares.py ALL.txt GIL.txt
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

PHASES = {"update": "MultiTaskSAC.update (paco/agent.py", "env_step": "VectorEnv.step (gymnasium",
          "act": "MultiTaskSAC.explore (paco/agent.py", "sample": "TaskReplayBuffer.sample (",
          "store": "TaskReplayBuffer.add (", "evaluate": "evaluate_planned ("}
LOOP = "_Trainer.run (paco/train.py"


def samples(path: str) -> dict[str, int]:
    """Samples inside the training loop, and in each phase of it."""
    counts = dict.fromkeys([*PHASES, "loop"], 0)
    for line in Path(path).read_text().splitlines():
        stack, _, n = line.rstrip().rpartition(" ")
        if LOOP not in stack:
            continue
        counts["loop"] += int(n)
        for phase, frame in PHASES.items():
            if frame in stack:
                counts[phase] += int(n)
    return counts


if __name__ == "__main__":
    every, gil = samples(sys.argv[1]), samples(sys.argv[2])
    print(json.dumps({phase: {"share_of_loop": every[phase] / max(every["loop"], 1),
                              "gil_held_share": gil[phase] / max(every[phase], 1)}
                      for phase in [*PHASES, "loop"]}, indent=2))
