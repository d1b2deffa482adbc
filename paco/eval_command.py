"""``paco eval``: evaluate a checkpoint and print its per-task success table. Heavy imports
wait until `run`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from paco.counts import count
from paco.errors import PacoError


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``paco eval``'s options."""
    from paco.config import BEST_EVAL_SEED, EVAL_SEED

    p.description = None  # paco eval --help shows its usage and options only
    p.add_argument("--checkpoint", type=Path,
                   help="checkpoint file or run folder (default: newest under checkpoints/)")
    p.add_argument("--best", action="store_true",
                   help="the run folder's best checkpoint (checkpoints/best.ckpt), not its newest")
    p.add_argument("--episodes", type=count, help="episodes per task (default: the run's)")
    p.add_argument("--seed", type=count,
                   help=f"evaluation seed (default: {EVAL_SEED}); a best checkpoint is "
                        f"evaluated on goal draws seeded anew from it (default: {BEST_EVAL_SEED})")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run(args: argparse.Namespace) -> int:
    from paco.checkpoint import latest_run
    from paco.config import BEST_EVAL_SEED, EVAL_SEED
    from paco.envs import make_vector_env, reseed_goal_draws
    from paco.evaluate import evaluate, format_table
    from paco.policy import load

    path = args.checkpoint or latest_run()
    if args.episodes is not None and args.episodes < 1:
        raise PacoError("--episodes must be >= 1")
    if args.seed is not None and args.seed < 0:
        raise PacoError("--seed must be >= 0")
    policy = load(path, best=args.best)
    cfg = policy.config
    episodes = args.episodes or cfg.eval_episodes
    chosen = policy.selection
    seed = args.seed if args.seed is not None else BEST_EVAL_SEED if chosen else EVAL_SEED
    envs = make_vector_env(policy.tasks, cfg.env, cfg.seed)
    if chosen:  # its score was measured on training's draws: report it on others
        reseed_goal_draws(envs, seed, cfg.seed)
    success = evaluate(policy.agent.eval_actions, envs, episodes, seed)
    envs.close()
    if chosen:
        print(_best_note(chosen, cfg.env.goals, seed), file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps({
            "checkpoint": str(policy.path),
            "episodes": episodes,
            "seed": seed,
            **({"chosen_on": chosen} if chosen else {}),
            "success": dict(zip(policy.tasks, map(float, success), strict=True)),
            "mean_success": float(success.mean()),
        }, indent=2))
    else:
        print(f"checkpoint: {policy.path}  ({episodes} episodes per task)")
        print(format_table(policy.tasks, success))
    return 0


def _best_note(chosen: dict[str, Any], goals: str, seed: int) -> str:
    """The line saying which best checkpoint this is, and on which episodes it is measured."""
    head = (f"best checkpoint: the one at {chosen['env_steps']} env steps, chosen on its mean "
            f"success {chosen['mean_success']:.2f} in training's evaluation")
    if goals == "fixed":  # every episode repeats the task's one goal: none can be fresh
        return (f"{head}; with fixed goals every episode repeats its task's goal, so the success "
                "below is on the episodes it was chosen on and is biased upward")
    return (f"{head}; the success below is on fresh episodes: new draws of the tasks' goals, "
            f"seeded {seed}")
