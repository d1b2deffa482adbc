"""Trace what the gradient search does to a good starting point: success, temperature,
entropy, Q and w, every ``--every`` env steps.

It runs `continual.search`'s gradient phase by hand (the same view, learner and scorer), from
one old task's w, with three knobs the search does not have: the temperature to start from
(``init_alpha``, as the search does, or the old task's own), the critic to start from (a new
one, as the search does, or a trainable copy of the base's shared critic, composed at w as
the old task's is), and a number of updates during which w is held at its start, so that
only the critic learns.

    python results/growth/search_trace.py --task reach-wall-v3 --start-w 0 --alpha reset
    python results/growth/search_trace.py --task reach-wall-v3 --start-w 0 --alpha task \
        --hold-w 3000 --steps 8000
    python results/growth/search_trace.py --task reach-wall-v3 --start-w 0 --alpha task \
        --critic task
"""

from __future__ import annotations

import argparse
import copy
import math
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from continual.extend import load_base
from continual.sac import NewTaskCritic, TaskLearner, task_view
from continual.scoring import Scorer


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path,
                   default=Path("checkpoints/quick/checkpoints/step_000000300000.ckpt"))
    p.add_argument("--task", default="reach-wall-v3")
    p.add_argument("--start-w", type=int, default=0, help="the old task whose w to start from")
    p.add_argument("--alpha", choices=("reset", "task"), default="reset",
                   help="start at init_alpha (as the search does) or at that task's own α")
    p.add_argument("--critic", choices=("new", "task"), default="new",
                   help="a new critic (as the search) or a trainable copy of the base's")
    p.add_argument("--hold-w", type=int, default=0, help="updates with w held at its start")
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--every", type=int, default=1000)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0, help="torch's seed (the new critic's draws)")
    a = p.parse_args()
    torch.manual_seed(a.seed)

    base = load_base(a.checkpoint)
    agent, config = base.agent, base.config
    w0 = agent.composition.detach()[a.start_w].clone()
    log_alpha = (math.log(agent.cfg.init_alpha) if a.alpha == "reset"
                 else float(agent.log_alpha.detach()[a.start_w]))
    actor = copy.deepcopy(agent.actor).requires_grad_(False)
    critic = (NewTaskCritic(agent.cfg) if a.critic == "new"
              else copy.deepcopy(agent.critic).requires_grad_(True))
    view = task_view(agent.cfg, actor, critic, w0, log_alpha)
    batch = max(1, config.agent.batch_size // len(base.tasks))
    learner = TaskLearner(a.task, config.env, config.seed, a.steps, batch,
                          config.exploration_steps, 7)
    scorer = Scorer(a.task, config.env, config.seed, a.episodes, 12345)
    print(f"{a.task} from the w of {base.tasks[a.start_w]}, α {math.exp(log_alpha):.3f}, "
          f"{a.critic} critic, w held for {a.hold_w} updates, batch {batch}")

    seen: dict[str, list[float]] = {}

    def record(stats: dict[str, torch.Tensor]) -> None:
        for key in ("critic_loss", "entropy", "q_mean"):
            seen.setdefault(key, []).append(float(stats[key].float().mean()))

    plain_step = learner.step

    def step(v) -> None:  # the learner's step, recording its stats and holding w
        stats = plain_step(v)
        if stats is None:
            return
        record(stats)
        if learner.updates <= a.hold_w:
            with torch.no_grad():
                v.composition.copy_(w0[None])

    def evaluate(at: int) -> bool:
        w = view.composition.detach()[0].clone()
        s = scorer(actor, w[None])[0]
        recent = {k: round(float(np.mean(v[-a.every:])), 2) for k, v in seen.items()}
        print(f"step {at}: success {s.success:.2f}, return {s.ret:.0f}, "
              f"α {view.log_alpha.exp().item():.3f}, w {[round(x, 2) for x in w.tolist()]}, "
              f"{recent}", flush=True)
        return False

    evaluate(0)
    learner.step = step
    learner.run(view, a.steps, a.every, evaluate, tqdm(disable=True))
    learner.close()
    scorer.close()


if __name__ == "__main__":
    main()
