"""extension.json as `continual.record` reads and writes it: format 2, the committed format-1
reports, an unknown format, and forward transfer where search and growth meet."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from analysis.loader import load_extension
from continual.record import FORMAT, ExtensionRecord, read_record
from continual.report import format_report, forward_transfer
from paco.cli import main
from paco.errors import PacoError

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = sorted(p for p in (ROOT / "results").rglob("*extension.json")
                   if "benchmark" not in p.parts)
"""The reports committed under results/ (format 1: written before the key), but not the
benchmark's, which are being written while it runs."""


def _point(steps: int, success: float) -> dict:
    return {"steps": steps, "success": success, "return": 10.0 * success, "w": [0.5, 0.5, 0.0]}


def _report(search: list[tuple[int, float]], growth: list[tuple[int, float]]) -> dict:
    """A format-2 report of one grown stage with these search and growth curves."""
    stats = {"masked_updates": 0, "longest_masked_run": 0, "critic_loss_start": 1.5,
             "critic_loss_end": 0.25}
    stage = {
        "task": "door-close-v3", "decision": "grown", "threshold": 0.8, "k_before": 2,
        "k_after": 3, "policy_floats": 1234,
        "search": {"strategy": "gradient",
                   "candidates": [{"name": "w of reach-v3", "chosen": True, "success": 0.2,
                                   "return": 2.0, "w": [1.0, 0.0]}],
                   "curve": [_point(*p) for p in search], "steps": search[-1][0], "updates": 9,
                   "best": {"success": 0.6, "return": 6.0, "w": [0.5, 0.5]},
                   "diverged_at": None, "gave_up_at": None, **stats},
        "growth": {"groups": 1, "curve": [_point(*p) for p in growth], "steps": 20,
                   "updates": 20, "best": {"success": 1.0, "return": 10.0}, "diverged_at": None,
                   **stats},
        "episodes": 2, "steps": 30, "updates": 29, "eval_steps": 600, "success": 1.0,
        "distinct_episodes": 2,
        "old_tasks": {"success_before": {"reach-v3": 1.0}, "success_after": {"reach-v3": 1.0},
                      "action_diff_by_path": {"all_tasks_batch": 0.0}, "max_abs_action_diff": 0.0,
                      "probe_observations": 300},
        "forward_transfer": 0.5, "forward_transfer_steps": 30, "wall_time_s": 6.0,
    }
    return {
        "format": FORMAT, "base_checkpoint": "checkpoints/quick/checkpoints/step_1.ckpt",
        "base_tasks": ["reach-v3"], "base_policy_floats": 1000, "new_tasks": ["door-close-v3"],
        "options": {"recipe": "scratch", "search_steps": 10, "grow_steps": 20, "grow_groups": 1,
                    "method": "paco"},
        "references": {"door-close-v3": "checkpoints/ref"}, "eval_seed": 12345,
        "eval_distinct_episodes": 2, "stages": [stage],
        "forgetting_matrix": {"tasks": ["reach-v3", "door-close-v3"], "stages": ["base", "door-close-v3"],
                              "success": [[1.0, None], [1.0, 1.0]]},
        "metrics": {"average_success": 1.0, "forgetting": {"reach-v3": 0.0, "door-close-v3": 0.0},
                    "mean_forgetting": 0.0},
        "forward_transfer": {"per_task": {"door-close-v3": 0.5}, "mean": 0.5},
        "checkpoint": "out/checkpoints/step_2.ckpt", "report": "out/extension.json",
    }


def test_a_format_2_report_round_trips_through_its_record():
    data = _report([(0, 0.2), (10, 0.6)], [(10, 0.0), (20, 0.5), (30, 1.0)])
    record = ExtensionRecord.from_json(json.loads(json.dumps(data)))
    assert record.to_json() == data  # key for key, value for value
    assert ExtensionRecord.from_json(json.loads(json.dumps(record.to_json()))) == record
    assert record.recipe == "scratch" and record.stages[0].transfer.value == 0.5


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: str(p.relative_to(ROOT)))
def test_committed_format_1_reports_load_and_format(path):
    """Each committed report (no format key) loads; its record writes format 2 and reads back
    as the same record; the text report shows its numbers as the JSON holds them."""
    data = json.loads(path.read_text())
    assert "format" not in data
    record = read_record(path)
    again = ExtensionRecord.from_json(json.loads(json.dumps(record.to_json())))
    assert again == record and record.to_json()["format"] == 2
    text = format_report(record)
    for i, stage in enumerate(data["stages"]):
        curve = stage["search"]["curve"] + (stage["growth"]["curve"] if stage["growth"] else [])
        assert record.stages[i].curve == [(p["steps"], p["success"]) for p in curve]
        assert f"stage {i + 1}/{len(data['stages'])}: {stage['task']}" in text
        assert f"new task:     success {stage['success']:.2f} as `paco eval`" in text
    assert text.endswith(f"extended checkpoint: {data['checkpoint']}\nreport: {data['report']}")
    assert load_extension(path).stages[0].task == data["stages"][0]["task"]


def test_a_report_of_an_unknown_format_is_refused_in_one_line(tmp_path, capsys):
    data = _report([(0, 0.2)], [(0, 0.2), (30, 1.0)]) | {"format": 3}
    out = tmp_path / "ext"
    out.mkdir()
    (out / "extension.json").write_text(json.dumps(data))
    for read in (read_record, load_extension):
        with pytest.raises(PacoError, match=r"extension report of format 3; this paco reads "
                                            r"formats 1 and 2"):
            read(out / "extension.json")
    assert main(["extend", "--resume", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "extension report of format 3" in err, err


def test_a_report_missing_a_key_is_refused_naming_it(tmp_path):
    data = _report([(0, 0.2)], [(0, 0.2), (30, 1.0)])
    del data["stages"][0]["old_tasks"]
    with pytest.raises(PacoError, match="not a readable extension report: it has no 'old_tasks'"):
        ExtensionRecord.from_json(data)


def test_forward_transfer_takes_growths_point_where_search_and_growth_meet(tmp_path):
    """At step 10 the search's last point (0.6) and growth's first (0.0) meet; growth's policy
    acts from there, so the curve is 0.2, 0.0, 0.5, 1.0 at steps 0, 10, 20, 30 (not 0.6 at 10).
    Continual World's FT = (AUC - AUC_ref) / (1 - AUC_ref), trapezoids over the budget 30."""
    data = _report([(0, 0.2), (10, 0.6)], [(10, 0.0), (20, 0.5), (30, 1.0)])
    reference = [(0.0, 0.0), (10.0, 0.1), (20.0, 0.3), (30.0, 0.5)]
    ours = (10 * (0.2 + 0.0) / 2 + 10 * (0.0 + 0.5) / 2 + 10 * (0.5 + 1.0) / 2) / 30
    ref = (10 * (0.0 + 0.1) / 2 + 10 * (0.1 + 0.3) / 2 + 10 * (0.3 + 0.5) / 2) / 30
    by_hand = (ours - ref) / (1 - ref)
    assert by_hand == pytest.approx(4.5 / 23.5)
    stage = ExtensionRecord.from_json(data).stages[0]
    assert forward_transfer(stage.curve, reference, 30) == pytest.approx(by_hand, abs=1e-12)
    # the analysis reads the same curve from the file, and gets the same value
    (tmp_path / "extension.json").write_text(json.dumps(data))
    loaded = load_extension(tmp_path).stages[0]
    assert forward_transfer(list(loaded.curve), reference, 30) == pytest.approx(by_hand, abs=1e-12)
    # keeping the higher point at step 10 would have counted the search's 0.6 there
    assert forward_transfer(stage.curve, reference, 30) < (17 / 30 - ref) / (1 - ref) - 0.1


def test_resume_keeps_a_format_1_reports_settings_without_a_recipe(tmp_path):
    """A report from before recipes records only the settings: resuming it keeps them, with no
    recipe name; one that names a recipe keeps that too."""
    from continual.extend import _recorded_options

    old = _report([(0, 0.2)], [(0, 0.2), (30, 1.0)])
    del old["format"]
    old["options"] = {"search_steps": 10, "grow_steps": 20, "grow_init": "fresh",
                      "search_patience": 0}
    opts = _recorded_options(tmp_path, ExtensionRecord.from_json(old), False, True)
    assert opts.recipe is None and (opts.grow_init, opts.search_patience) == ("fresh", 0)
    assert (opts.search_steps, opts.progress, opts.tensorboard) == (10, False, True)
    new = _report([(0, 0.2)], [(0, 0.2), (30, 1.0)])
    assert _recorded_options(tmp_path, ExtensionRecord.from_json(new), True, True).recipe == "scratch"
