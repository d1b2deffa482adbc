"""Why drawer-open sits on its plateau: what a trained policy's drawer-open episode earns, what
it earns if its hand is made to pull (action y = -1 from a step on, the rest as the policy
acts), and what Meta-World's scripted policy earns, per step, under the v2 reward and under
reweighted terms (``env.drawer_open_weights``). One fixed-goal episode each, deterministic.

    python results/transfer/drawer_open_plateau.py --checkpoint transfer
"""

from __future__ import annotations

import argparse

import numpy as np
from metaworld.policies import SawyerDrawerOpenV3Policy

import paco
from paco.config import EnvConfig
from paco.envs import make_task_env

TASK = "drawer-open-v3"


def episode(act, steps: int, seed: int) -> dict[str, np.ndarray]:
    """One fixed-goal episode of ``act(obs, t)``: per-step caging and opening terms, handle
    error and the hand's offset from the handle."""
    env = make_task_env(TASK, EnvConfig(tasks=(TASK,), goals="fixed", episode_length=steps), seed)
    obs, _ = env.reset(seed=0)
    rows = []
    for t in range(steps):
        obs, _, _, _, info = env.step(act(obs, t))
        rows.append((info["grasp_reward"], info["in_place_reward"], info["obj_to_target"],
                     info["success"], *(obs[:3] - obs[4:7])))
    env.close()
    r = np.array(rows)
    return {"caging": r[:, 0], "opening": r[:, 1], "error": r[:, 2], "success": r[:, 3],
            "offset": r[:, 4:7]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--pull-from", type=int, default=100, help="step from which y = -1")
    p.add_argument("--weights", default="0.4,1.6", help="the reweighted terms to compare")
    args = p.parse_args()
    policy = paco.load(args.checkpoint)
    task = TASK if TASK in policy.tasks else 0
    seed = policy.config.seed
    scripted = SawyerDrawerOpenV3Policy()

    def learned(obs, t):
        return policy.act(obs[None], task)[0]

    def pulled(obs, t):
        a = learned(obs, t).copy()
        if t >= args.pull_from:
            a[1] = -1.0
        return a

    a, b = (float(x) for x in args.weights.split(","))
    print(f"{args.checkpoint} at {policy.env_steps} env steps; one fixed-goal episode of "
          f"{args.steps} steps (seed {seed}); reward per step, mean over the last 50 steps")
    print(f"| policy | success (any step) | min handle error (m) | v2: 5 (caging + opening) | "
          f"5 ({a:g} caging + {b:g} opening) | hand − handle, last step (m) |")
    print("|---|---|---|---|---|---|")
    for name, act in ((f"{args.checkpoint}", learned),
                      (f"the same, with y = -1 from step {args.pull_from}", pulled),
                      ("Meta-World's scripted policy", lambda obs, t: scripted.get_action(obs))):
        e = episode(act, args.steps, seed)
        c, o = e["caging"][-50:], e["opening"][-50:]
        print(f"| {name} | {e['success'].max():.0f} | {e['error'].min():.3f} | "
              f"{5 * (c + o).mean():.2f} | {5 * (a * c + b * o).mean():.2f} | "
              f"{np.round(e['offset'][-1], 3).tolist()} |")


if __name__ == "__main__":
    main()
