"""``paco eval``: evaluate a checkpoint and print its per-task success table. The options are
checked before the checkpoint and its modules load."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from paco.config import EVAL_SEED, MAX_INIT_NOISE
from paco.counts import count
from paco.errors import PacoError


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``paco eval``'s options."""
    p.description = None  # paco eval --help shows its usage and options only
    p.add_argument("--checkpoint", type=Path,
                   help="checkpoint file, run folder, or shipped base (transfer, quick); default: your "
                        "newest run under checkpoints/, else the shipped transfer base")
    p.add_argument("--best", action="store_true",
                   help="the run folder's best checkpoint (checkpoints/best.ckpt), not its newest")
    p.add_argument("--episodes", type=count, help="episodes per task (default: the run's)")
    p.add_argument("--seed", type=count,
                   help=f"chooses the episodes: which of each task's 50 goals, in which order "
                        f"(default: {EVAL_SEED}); the same seed gives the same episodes")
    p.add_argument("--init-noise", type=float, metavar="METRES",
                   help="offset the hand's start of each episode by up to this much per axis "
                        f"(at most {MAX_INIT_NOISE}), so that fixed-goal episodes differ "
                        "(default: the run's eval_init_noise, 0 unless set)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run(args: argparse.Namespace) -> int:
    """Check the options, load the checkpoint, evaluate it and print the table (or JSON)."""
    if args.episodes is not None and args.episodes < 1:
        raise PacoError("--episodes must be >= 1")
    if args.seed is not None and args.seed < 0:
        raise PacoError("--seed must be >= 0")
    if args.init_noise is not None and not 0 <= args.init_noise <= MAX_INIT_NOISE:
        raise PacoError(f"--init-noise must be in [0, {MAX_INIT_NOISE}] metres")
    from paco.bases import default_checkpoint
    from paco.policy import evaluate_policy, load

    policy = load(args.checkpoint or default_checkpoint(), best=args.best)
    episodes = args.episodes or policy.config.eval_episodes
    seed = EVAL_SEED if args.seed is None else args.seed
    result = evaluate_policy(policy, episodes, seed, args.init_noise)
    chosen = policy.selection
    if chosen:
        print(best_note(chosen, result.fresh, episodes),
              file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps({"checkpoint": str(policy.path), **({"chosen_on": chosen} if chosen else {}),
                          **result.to_json()}, indent=2))
    else:
        print(f"checkpoint: {policy.path}  ({episodes} episodes per task, seed {seed})")
        print(result.table())
    return 0


def best_note(chosen: dict[str, Any], fresh: int | None, episodes: int) -> str:
    """The line saying which best checkpoint this is, and how many of the episodes below
    differ from those it was chosen on."""
    head = (f"best checkpoint: the one at {chosen['env_steps']} env steps, chosen on its mean "
            f"success {chosen['mean_success']:.2f} in training's evaluation")
    if fresh == episodes:
        return (f"{head}; the success below is on {episodes} other "
                f"episode{'s' * (episodes != 1)} per task")
    if not fresh:
        return (f"{head}; the episodes below are the ones it was chosen on (a fixed goal and "
                "no --init-noise), so its success is biased upward")
    return (f"{head}; {fresh} of the {episodes} episodes per task below are other than those it "
            "was chosen on (each task has 50 goals)")
