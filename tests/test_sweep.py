"""paco sweep: recipes expand to the paper's grids; a real local Ray sweep with a trial killed
mid-run, a serial sweep with a trial that keeps failing, and Ray missing."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from paco.commands.sweep import train_parser
from paco.commands.train import train_config_from_args
from paco.config import VARIANTS, variant_name
from paco.errors import PacoError
from paco.sweep.driver import new_sweep
from paco.sweep.grid import RECIPES, TABLE6_POINTS, M, parse_seeds, parse_variants, plan

# Smoke-sized trials: a couple of seconds of training after the imports.
TINY = ["--preset", "smoke", "--set", "exploration_steps=5", "--episode-length", "10",
        "--eval-every", "20"]


def sweep(*args: str) -> list[str]:
    return [sys.executable, "-m", "paco.cli", "sweep", "--no-progress", *args]


def index(out: Path) -> dict:
    return json.loads((out / "sweep.json").read_text())


def last_row(run: Path) -> str:
    return (run / "metrics.csv").read_text().strip().splitlines()[-1]


@pytest.mark.parametrize(("name", "benchmark", "goals", "variants", "steps", "points", "k"), [
    ("table4", "mt10", "fixed", ("paco", "mtsac"), 20 * M, (20 * M,), 5),
    ("table5", "mt50", "random", ("paco", "mtsac"), 100 * M, (100 * M,), 20),
    ("table6", "mt10", "random", ("paco", "mtsac"), 20 * M, TABLE6_POINTS, 5),
    ("figure5", "mt10", "random", ("paco", "maskout", "vanilla"), 20 * M, TABLE6_POINTS, 5),
])
def test_recipe_expands_to_the_papers_grid(name, benchmark, goals, variants, steps, points, k):
    p = plan(name)
    assert (p.variants, p.seeds, p.eval_points) == (variants, tuple(range(10)), points)
    assert p.settings == (f"env.benchmark={benchmark}", "env.tasks=", f"env.goals={goals}",
                          f"agent.num_groups={k}", f"total_steps={steps}", f"eval_every={M}")
    assert all(point % M == 0 for point in points)
    small = plan(name, 0.001)
    assert small.eval_points == tuple(point // 1000 for point in points)
    assert f"total_steps={steps // 1000}" in small.settings
    assert "eval_every=1000" in small.settings


def test_recipe_trials_are_paco_train_runs(tmp_path):
    assert set(RECIPES) == {"table4", "table5", "table6", "figure5"}
    s = new_sweep(tmp_path / "out", ["--preset", "smoke"], "table5", 0.001, None, "0-2",
                  train_parser())
    assert not (tmp_path / "out").exists()
    assert [t.name for t in s.trials] == [f"{v}-mt50-rand-s{i}" for v in ("paco", "mtsac")
                                          for i in range(3)]
    assert s.meta["eval_points"] == [100_000] and s.meta["view"] == "--tables"
    cfg = train_config_from_args(train_parser().parse_args(s.trials[1].args))
    assert (cfg.env.benchmark, cfg.env.tasks, cfg.env.goals) == ("mt50", (), "random")
    assert (variant_name(cfg.agent), cfg.seed, cfg.agent.num_groups) == ("paco", 1, 20)
    assert (cfg.total_steps, cfg.eval_every, cfg.agent.hidden) == (100_000, 1000, (32, 32))


def test_seed_and_variant_lists():
    assert parse_seeds("0-9") == list(range(10))
    assert parse_seeds("0,3,5-7") == [0, 3, 5, 6, 7]
    assert parse_variants("paco, maskout,vanilla") == ["paco", "maskout", "vanilla"]
    for bad in ("", "a", "3-1", "1,1", "-2"):
        with pytest.raises(PacoError):
            parse_seeds(bad)
    for bad in ("", "paco,paco", "care"):
        with pytest.raises(PacoError):
            parse_variants(bad)
    with pytest.raises(PacoError, match="scale"):
        plan("figure5", 2.0)


def test_ray_missing_says_how_to_install_it(tmp_path):
    code = ("import sys; sys.modules['ray'] = None; from paco.cli import main; "
            "sys.exit(main(sys.argv[1:]))")
    out = tmp_path / "sweep"
    r = subprocess.run([sys.executable, "-c", code, "sweep", "--preset", "smoke", "--out",
                        str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1] == (
        "paco sweep: error: Ray is not installed; install the extra with pip install -e "
        "'.[ray]' in the paco checkout (or pip install 'ray[default]>=2.9'), or run the trials "
        "one by one with --local-serial")
    assert not out.exists()


def _trial_pid(run_dir: Path) -> int | None:
    for proc in Path("/proc").iterdir():
        try:
            cmd = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"paco.sweep.trial" in cmd and str(run_dir).encode() in cmd:
            return int(proc.name)
    return None


def test_local_ray_sweep_of_two_smoke_trials_one_killed_mid_run(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "sweep"
    names = ["paco-2tasks-rand-s0", "vanilla-2tasks-rand-s0"]
    killed = out / names[0]
    proc = subprocess.Popen(sweep(*TINY, "--steps", "200", "--variant", "paco,vanilla",
                                  "--cpus-per-trial", "1", "--out", str(out)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not list((killed / "checkpoints").glob("step_*.ckpt")) and time.time() < deadline:
        time.sleep(0.05)
    pid = _trial_pid(killed)
    assert pid is not None, "the trial did not start"
    os.kill(pid, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=100)
    assert proc.returncode == 0, stderr

    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == names
    idx = index(out)
    assert idx["runner"]["mode"] == "ray:local" and idx["summary"] == {"done": 2}
    for trial, name in zip(idx["trials"], names, strict=True):
        assert (trial["name"], trial["run_dir"], trial["state"]) == (name, name, "done")
        assert trial["env_steps"] == trial["total_steps"] == 200
        run = out / name
        agent = json.loads((run / "config.json").read_text())["config"]["agent"]
        assert {k: agent[k] for k in ("network", "extreme_loss")} == VARIANTS[trial["variant"]]
        assert last_row(run).startswith("200,")
        assert list((run / "checkpoints").glob("step_*.ckpt"))
    assert [t["returncodes"] for t in idx["trials"]] == [[-9, 0], [0]]
    assert f"{names[0]}: stopped by SIGKILL; retrying from its newest checkpoint (retry 1 of 2)" \
        in stderr
    assert "resuming" in (out / f"{names[0]}.log").read_text()
    assert "2 trials: 2 done" in stdout


def test_trial_that_keeps_failing_is_reported(tmp_path):
    out = tmp_path / "sweep"
    # Without mask-out the scaled loss reaches the weights: every attempt refuses its NaNs.
    r = subprocess.run(sweep(*TINY, "--steps", "60", "--variant", "vanilla", "--inject-fault",
                             "push-v3@0:1e30", "--max-retries", "1", "--local-serial",
                             "--out", str(out)), capture_output=True, text=True, timeout=90)
    assert r.returncode == 1
    trial = index(out)["trials"][0]
    assert (trial["state"], trial["attempts"], trial["returncodes"]) == ("failed", 2, [2, 2])
    assert "NaN or Inf" in trial["error"]
    assert "failed: vanilla-2tasks-rand-s0: exited with code 2" in r.stdout
