"""paco's SAC against a peer implementation, Stable-Baselines3's SAC, at equal settings and
budget on one Meta-World task, evaluated the same way.

Both learn one task with the settings common for single-task SAC on continuous control:
[256, 256] hidden layers, batch 256, learning rate 3e-4 for actor, critics and α, replay of
1M, 10k uniform random warm-up steps, target entropy −|A| = −4, γ = 0.99, τ = 0.005, one
update per env step. Both step the same env (paco's: Meta-World 3, reward v2, goals
observable, fixed goal, ``--episode-length``) and are evaluated with paco's planned episodes
(`paco.evaluate.plan_episodes`: the fixed goal, the hand's start offset by up to
``--init-noise`` so that the deterministic policy's episodes differ).

Stable-Baselines3 is installed for this script only (``pip install stable-baselines3``); it
is not a dependency of paco. Run from the repository root::

    python results/peer-sac/peer_sac.py --task drawer-open-v3 --steps 200000 --seed 0 \\
        --out results/peer-sac/drawer-open-s0.csv

It writes one CSV row per evaluation and learner (``learner, env_steps, success,
mean_return, episodes, distinct``). ``--learner paco`` or ``sb3`` runs one of them.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from paco.config import EnvConfig
from paco.envs import make_task_env, make_vector_env
from paco.evaluate import evaluate_planned, plan_episodes

SETTINGS = {"hidden": (256, 256), "batch": 256, "lr": 3e-4, "buffer": 1_000_000,
            "warmup": 10_000, "target_entropy": -4.0, "gamma": 0.99, "tau": 0.005}


def env_config(args: argparse.Namespace) -> EnvConfig:
    return EnvConfig(tasks=(args.task,), goals="fixed", episode_length=args.episode_length)


def evaluate(act, args: argparse.Namespace, step: int) -> dict:
    """paco's planned evaluation of a policy ``act(obs (1, 39)) -> actions (1, 4)``."""
    envs = make_vector_env([args.task], env_config(args), args.seed, planned=True)
    plan = plan_episodes((args.seed, step), args.eval_episodes, "fixed", args.init_noise)
    out = evaluate_planned(act, envs, plan)
    envs.close()
    return {"env_steps": step, "success": float(out.success[0]),
            "mean_return": round(float(out.mean_return[0]), 2), "episodes": plan.episodes,
            "distinct": plan.distinct}


def run_sb3(args: argparse.Namespace) -> list[dict]:
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    env = make_task_env(args.task, env_config(args), args.seed)
    s = SETTINGS
    model = SAC("MlpPolicy", env, learning_rate=s["lr"], buffer_size=s["buffer"],
                learning_starts=s["warmup"], batch_size=s["batch"], tau=s["tau"],
                gamma=s["gamma"], train_freq=1, gradient_steps=1, ent_coef="auto",
                target_entropy=s["target_entropy"], seed=args.seed,
                policy_kwargs={"net_arch": list(s["hidden"])}, verbose=0)
    rows: list[dict] = []

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % args.eval_every == 0:
                def act(obs):
                    return model.predict(obs, deterministic=True)[0].reshape(1, -1)

                rows.append({"learner": "sb3", **evaluate(act, args, self.num_timesteps)})
                print(rows[-1], flush=True)
            return True

    model.learn(total_timesteps=args.steps, callback=Evaluate())
    return rows


def run_paco(args: argparse.Namespace) -> list[dict]:
    """``paco train`` with the same settings (the one-hot MLP on one task is plain SAC), then
    its checkpoints evaluated as the peer's are."""
    import paco

    run = Path("checkpoints") / f"peer-paco-{Path(args.out).stem}"
    s = SETTINGS
    cmd = [sys.executable, "-m", "paco.cli", "train", "--tasks", args.task, "--variant", "mtsac",
           "--goals", "fixed", "--episode-length", str(args.episode_length),
           "--steps", str(args.steps), "--seed", str(args.seed), "--eval-every",
           str(args.eval_every), "--eval-episodes", str(args.eval_episodes),
           "--set", f"eval_init_noise={args.init_noise}", "--no-progress", "--run-dir", str(run),
           "--set", "agent.hidden=256,256", "--set", f"agent.batch_size={s['batch']}",
           "--set", "warmup_actions=uniform", "--set", f"exploration_steps={s['warmup']}",
           "--set", f"buffer_per_task={s['buffer']}", "--set", f"agent.alpha_lr={s['lr']}",
           "--set", f"agent.target_entropy={s['target_entropy']}",
           "--set", "agent.log_alpha_min=none", "--set", "agent.log_alpha_max=none",
           "--set", "agent.std_transform=tanh", "--set", "agent.init=torch"]
    print(" ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, check=True)
    rows = []
    with open(run / "metrics.csv", newline="") as f:
        for r in csv.DictReader(f):
            rows.append({"learner": "paco", "env_steps": int(r["env_steps"]),
                         "success": float(r[f"success_{args.task}"]),
                         "mean_return": float(r[f"return_{args.task}"]),
                         "episodes": args.eval_episodes,
                         "distinct": int(r["eval_distinct_episodes"])})
    paco.load(run)  # the run's checkpoint loads, as every paco run's does
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="drawer-open-v3")
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episode-length", type=int, default=500)
    p.add_argument("--eval-every", type=int, default=20_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--init-noise", type=float, default=0.01)
    p.add_argument("--learner", choices=["both", "sb3", "paco"], default="both")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    SETTINGS["warmup"] = min(SETTINGS["warmup"], args.steps // 2)  # a short check learns too
    start, rows = time.time(), []
    for learner in (["sb3", "paco"] if args.learner == "both" else [args.learner]):
        rows += run_sb3(args) if learner == "sb3" else run_paco(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"{len(rows)} rows in {out} ({(time.time() - start) / 60:.1f} min); "
          f"final success: {[(r['learner'], r['success']) for r in rows[-2:]]}")
    return 0 if np.isfinite([r["mean_return"] for r in rows]).all() else 1


if __name__ == "__main__":
    raise SystemExit(main())
