"""Every command checks its arguments before anything heavy loads: a bad argument is one line
and exit 2 with torch, Meta-World and MuJoCo never imported. The static lists that make that
possible (task names, built-in networks, bench cases and sizes) equal the real ones."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import pytest
from metaworld import env_dict

from paco import bench
from paco.commands import bench as bench_command
from paco.config import BUILTIN_NETWORKS, PRESETS, validate
from paco.errors import PacoError
from paco.nn import NETWORKS
from paco.task_names import ALL_TASKS, BENCHMARKS

HEAVY = ("torch", "metaworld", "mujoco")

PROBE = f"""
import json, sys
from paco.cli import main
try:
    rc = main(json.loads(sys.argv[1]))
except SystemExit as e:  # argparse's own errors
    rc = e.code
print(json.dumps([rc, [m for m in {HEAVY!r} if m in sys.modules]]))
"""


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["train", "--steps", "-1"], "total_steps (--steps) must be in [1, 1e12]"),
        (["train", "--steps", "ten"], "expects a whole number"),
        (["train", "--preset", "nope"], "unknown preset 'nope'"),
        (["train", "--set", "nope=1"], "unknown config key 'nope'"),
        (["train", "--set", "agent.network=nope"], "agent.network must be one of compositional, onehot"),
        (["train", "--tasks", "reach-v9"], "unknown task 'reach-v9'; did you mean reach-v3?"),
        (["train", "--tasks", "reach-v2,reach-v3"], "task listed twice: reach-v3"),
        (["train", "--preset", "smoke", "--inject-fault", "door-open-v3@10:2"],
         "--inject-fault task door-open-v3 is not one of the run's tasks"),
        (["eval", "--episodes", "0"], "--episodes must be >= 1"),
        (["extend", "--new-task", "drawer-clse-v2"],
         "unknown task 'drawer-clse-v2'; did you mean drawer-close-v3?"),
        (["extend", "--recipe", "nope", "--new-task", "drawer-close-v3"], "unknown recipe 'nope'"),
        (["extend", "--set", "extend.nope=1", "--new-task", "drawer-close-v3"],
         "unknown setting extend.nope"),
        (["analyze"], "choose a view"),
        (["analyze", "--pca", "--check"], "--check applies to --report"),
        (["bench", "--repeats", "0"], "--repeats must be >= 1"),
        (["bench", "--threads", "0"], "--threads must be >= 1"),
        (["sweep", "--cpus-per-trial", "0"], "--cpus-per-trial must be > 0"),
        (["sweep", "--local-serial", "--address", "auto"], "cannot go with --local-serial"),
    ],
)
def test_argument_error_is_one_line_before_anything_heavy_loads(tmp_path, argv, needle):
    done = subprocess.run([sys.executable, "-c", PROBE, json.dumps(argv)], capture_output=True,
                          text=True, cwd=tmp_path, timeout=120)
    rc, loaded = json.loads(done.stdout.strip().splitlines()[-1])
    lines = [line for line in done.stderr.strip().splitlines() if not line.startswith("note:")]
    assert rc == 2, done.stderr
    assert len(lines) == 1 and needle in lines[0], done.stderr
    assert loaded == [], f"paco {' '.join(argv)} loaded {loaded} before its error"


def test_command_line_dispatch_exits_2_with_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "paco.cli", "train", "--tasks", "reach-v9"],
                          capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert done.returncode == 2
    assert done.stderr == "paco train: error: unknown task 'reach-v9'; did you mean reach-v3?\n"


def test_building_every_parser_loads_nothing_heavy():
    code = ("import sys; from paco.cli import build_parser; build_parser(); "
            f"print([m for m in {HEAVY + ('matplotlib', 'pandas')!r} if m in sys.modules])")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"


def test_static_task_names_are_metaworlds():
    assert tuple(env_dict.ALL_V3_ENVIRONMENTS) == ALL_TASKS
    assert {"mt10": tuple(env_dict.MT10_V3), "mt50": tuple(env_dict.MT50_V3)} == BENCHMARKS


def test_builtin_networks_are_those_paco_nn_declares():
    """In a fresh process, where no test has registered a network."""
    code = "import json, paco.nn; print(json.dumps(list(paco.nn.NETWORKS)))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert tuple(json.loads(done.stdout)) == BUILTIN_NETWORKS


def test_validate_accepts_a_network_registered_in_paco_nn():
    config = PRESETS["smoke"]
    registered = replace(config, agent=replace(config.agent, network="registered"))
    with pytest.raises(PacoError, match="agent.network must be one of compositional, onehot$"):
        validate(registered)
    NETWORKS["registered"] = NETWORKS["compositional"]
    try:
        assert validate(registered) is registered
    finally:
        del NETWORKS["registered"]


def test_bench_command_offers_the_benchs_cases_and_sizes():
    assert bench_command.CASES == bench.CASES
    assert tuple(bench.SIZES) == bench_command.SIZES
