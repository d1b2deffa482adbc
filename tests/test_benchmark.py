"""The extension benchmark's results (analysis/benchmark.py): forward transfer against a hand
computation on real run records, the aggregate, and summary.json true to its records."""

import csv
import json
import shutil
import sys
from pathlib import Path

import pytest

from analysis.benchmark import summarize, summary_json
from analysis.intervals import iqm

ROOT = Path(__file__).resolve().parents[1]
GROWTH = ROOT / "results" / "growth" / "runs"
BENCHMARK = ROOT / "results" / "benchmark"
TASK = "coffee-button-v3"


def hand_ft(ext_record: Path, ref_metrics: list[Path], budget: int = 60_000) -> float:
    """Continual World's forward transfer by hand: trapezoids on the 5k grid, the reference the
    mean of its seeds (0 at step 0), the extension's value at a step both phases evaluated
    growth's."""
    stage = json.loads(ext_record.read_text())["stages"][0]
    ours = {}
    for point in stage["search"]["curve"] + (stage["growth"]["curve"] if stage["growth"] else []):
        ours[point["steps"]] = point["success"]  # growth's points come after the search's
    refs = []
    for metrics in ref_metrics:
        with open(metrics, newline="") as f:
            refs.append({0: 0.0} | {int(float(r["env_steps"])): float(r[f"success_{TASK}"])
                                    for r in csv.DictReader(f)})
    grid = range(0, budget + 1, 5000)
    theirs = {x: sum(r[x] for r in refs) / len(refs) for x in grid}

    def area(values: dict) -> float:
        pairs = zip(grid, grid[1:], strict=False)
        return sum((values[a] + values[b]) / 2 * 5000 for a, b in pairs) / budget

    return (area({x: ours[x] for x in grid}) - area(theirs)) / (1 - area(theirs))


@pytest.fixture
def mini_benchmark(tmp_path):
    """Two seeds of a default-recipe extension, one of fine-tuning's place (the scratch
    recipe's records stand in) and one reference of coffee-button, laid out as the benchmark's
    runs/ folder, from the growth study's committed records."""
    runs = tmp_path / "runs" / TASK
    for source, name in ((f"best-shared-p10k-{TASK}-s0", "ext-s0"), (f"best-shared-p10k-{TASK}-s1", "ext-s1"),
                         (f"scratch-{TASK}-s0", "ft-s0"), (f"ref-{TASK}-s0", "ref-s0")):
        shutil.copytree(GROWTH / source, runs / name)
    study = {"tasks": [TASK, "hammer-v3"], "seeds": [0, 1],
             "budget": {"steps": 60_000, "search_steps": 20_000, "grow_steps": 40_000,
                        "eval_every": 5000, "eval_episodes": 10}}
    return study, tmp_path / "runs"


def test_forward_transfer_of_each_run_against_a_hand_computation(mini_benchmark):
    study, runs = mini_benchmark
    summary = summarize(study, runs)
    assert [r.task for r in summary.tasks] == [TASK]  # hammer has no records: left out
    result = summary.tasks[0]
    refs = [runs / TASK / "ref-s0" / "metrics.csv"]
    paco, tune = result.sides["paco"], result.sides["finetune"]
    assert paco.seeds == [0, 1] and tune.seeds == [0] and result.reference_seeds == [0]
    for seed, value in zip(paco.seeds, paco.forward_transfer, strict=True):
        assert value == pytest.approx(hand_ft(runs / TASK / f"ext-s{seed}" / "extension.json", refs))
    assert tune.forward_transfer[0] == pytest.approx(hand_ft(runs / TASK / "ft-s0" / "extension.json", refs))
    assert summary.complete == 0  # hammer has no runs, and fine-tuning one seed of two
    assert summary.forward_transfer_iqm["paco"].estimate == pytest.approx(iqm({TASK: paco.forward_transfer}))
    assert summary.forward_transfer_iqm["paco"].n == 2
    assert summary.positive_fraction["paco"].estimate == sum(v > 0 for v in paco.forward_transfer) / 2


def test_summary_json_is_valid_json_without_nan(mini_benchmark):
    study, runs = mini_benchmark
    text = summary_json(study, summarize(study, runs), runs)
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in summary.json"))
    assert data["tasks"] == study["tasks"] and data["tasks_with_records"] == 1
    assert set(data["per_task_forward_transfer"][TASK]) == {"paco", "finetune"}


def test_the_committed_summary_is_what_the_committed_records_give():
    study = json.loads((BENCHMARK / "tasks.json").read_text())
    expected = summary_json(study, summarize(study, BENCHMARK / "runs"), BENCHMARK / "runs")
    assert (BENCHMARK / "summary.json").read_text() == expected, (
        "results/benchmark/summary.json is stale: run python results/benchmark/benchmark.py report")


def test_the_task_list_is_the_documented_draw():
    sys.path.insert(0, str(BENCHMARK))
    try:
        import benchmark
    finally:
        sys.path.remove(str(BENCHMARK))
    committed = json.loads((BENCHMARK / "tasks.json").read_text())
    drawn = benchmark.draw(committed["seed"], committed["count"])
    assert {k: v for k, v in drawn.items() if k != "drawn"} == \
        {k: v for k, v in committed.items() if k != "drawn"}
    assert not set(committed["tasks"]) & (set(committed["base_tasks"]) | set(committed["tuning_tasks"]))


def test_a_reference_still_trains_what_the_committed_references_trained(tmp_path):
    """From commit 288bf12 on, ``--preset quick`` overlaps collection; the runner adds the
    in-turn settings to the fixed reference command, so a new reference's config is the
    committed ones' but for the settings a run may change (seed, run folder, device)."""
    sys.path.insert(0, str(BENCHMARK))
    try:
        import benchmark
    finally:
        sys.path.remove(str(BENCHMARK))
    from dataclasses import asdict, replace

    from paco.cli import build_parser
    from paco.commands.train import train_config_from_args
    from paco.config import from_dict

    study = json.loads((BENCHMARK / "tasks.json").read_text())
    job = next(j for j in benchmark.plan(study) if j.side == "ref" and j.seed == 0)
    argv = benchmark.command(study, job, tmp_path / "ref")[3:]  # after python -m paco.cli
    cfg = train_config_from_args(build_parser().parse_args(argv))
    saved = json.loads((BENCHMARK / "runs" / job.name / "config.json").read_text())
    committed = from_dict(saved["config"])
    assert not cfg.overlap_collection and cfg.env.vector_strategy == "sync"
    assert asdict(replace(cfg, device=committed.device)) == asdict(committed)
