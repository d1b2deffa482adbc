"""``paco analyze`` on files with known contents: tables, curves, the paper views, extend reports.

Run folders are written here (``config.json`` and ``metrics.csv`` with chosen success rates),
so every mean and std is known exactly. No training happens in this module.
"""

from __future__ import annotations

import csv
import json
import shutil
import statistics
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from sklearn.decomposition import PCA
from test_analysis import analyze, check_file, one_line_error

from analysis.loader import DATA_DIR
from continual.record import CurvePoint, ExtensionRecord, ForgettingMatrix, SequenceMetrics, read_record
from continual.report import sequence_metrics
from paco.config import VARIANTS, AgentConfig, EnvConfig, TrainConfig, to_dict
from paco.envs import BENCHMARKS

SHARED_PAPER = Path(__file__).resolve().parents[2] / "shared" / "paper"


def write_run(folder: Path, variant: str, seed: int, success: dict[int, float],
              tasks: tuple[str, ...] = (), goals: str = "random") -> Path:
    """A run folder as ``paco train`` leaves it, with ``mean_success`` at the given env steps."""
    cfg = TrainConfig(env=EnvConfig(tasks=tasks, goals=goals), agent=AgentConfig(**VARIANTS[variant]),
                      seed=seed)
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(
        {"config": to_dict(cfg), "tasks": list(tasks or BENCHMARKS["mt10"]), "seed": seed}))
    with open(folder / "metrics.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["env_steps", "updates", "mean_success"])
        writer.writerows([steps, steps // 10, value] for steps, value in success.items())
    return folder


# Mean success (fraction) per seed at 0.5M, 1M and 2M env steps, MT10 with random goals.
PACO = {0: [0.1, 0.2, 0.5], 1: [0.1, 0.4, 0.6], 2: [0.2, 0.9, 0.85]}
MTSAC = {0: [0.3, 0.35, 0.4], 1: [0.1, 0.25, 0.3]}
STEPS = [500_000, 1_000_000, 2_000_000]


@pytest.fixture
def sweep(tmp_path) -> Path:
    for seed, values in PACO.items():
        write_run(tmp_path / "sweep" / f"paco-s{seed}", "paco", seed, dict(zip(STEPS, values, strict=True)))
    for seed, values in MTSAC.items():
        write_run(tmp_path / "sweep" / f"mtsac-s{seed}", "mtsac", seed, dict(zip(STEPS, values, strict=True)))
    return tmp_path / "sweep"


def pct(values: list[float]) -> list[float]:
    return [100 * v for v in values]


def test_mean_and_sample_std_are_exact(sweep, capsys):
    rc, printed, err = analyze(capsys, "--tables", "--runs", str(sweep), "--at-steps", "1e6")
    assert rc == 0 and err == ""
    assert printed == [str(sweep / "analysis" / f"success_table.{s}") for s in ("md", "tex", "csv")]
    df = pd.read_csv(sweep / "analysis" / "success_table.csv", dtype={"step": str})
    for method, runs in (("PaCo", PACO), ("Multi-Task SAC", MTSAC)):
        for step, index in (("1000000", 1), ("final", 2)):
            values = pct([v[index] for v in runs.values()])
            row = df[(df["method"] == method) & (df["step"] == step)].iloc[0]
            assert row["n_seeds"] == len(values)
            assert row["success_mean"] == pytest.approx(statistics.mean(values), rel=1e-12)
            assert row["success_std_sample"] == pytest.approx(statistics.stdev(values), rel=1e-12)
            assert row["success_std_sample"] != pytest.approx(statistics.pstdev(values))
    markdown = (sweep / "analysis" / "success_table.md").read_text()
    # PaCo at 1M: 20, 40, 90 -> 50 ± sqrt(1300); final: 50, 60, 85 -> 65 ± sqrt(325).
    # Beside them, Table 6's PaCo at 1M and at its last step (20M).
    assert "| Method | K | Seeds | 1M | paper 1M | final (2M) | paper final |" in markdown
    assert "| PaCo | 5 | 3 | 50.0 ± 36.1 | 30.5 ± 9.5 | 65.0 ± 18.0 | 85.4 ± 4.5 |" in markdown
    assert "| Multi-Task SAC | – | 2 | 30.0 ± 7.1 | 34.9 ± 12.9 | 35.0 ± 7.1 | 62.9 ± 8.0 |" in markdown
    assert "sample standard deviation (ddof=1)" in markdown
    latex = (sweep / "analysis" / "success_table.tex").read_text()
    assert r"PaCo & 5 & 3 & 50.0 $\pm$ 36.1 & 30.5 $\pm$ 9.5" in latex
    assert "sample standard deviation (ddof=1)" in latex


def test_best_column_is_each_runs_best_evaluation_over_seeds(sweep, capsys):
    rc, _, _ = analyze(capsys, "--tables", "--runs", str(sweep))
    assert rc == 0
    df = pd.read_csv(sweep / "analysis" / "success_table.csv", dtype={"step": str})
    for method, runs in (("PaCo", PACO), ("Multi-Task SAC", MTSAC)):
        best = pct([max(v) for v in runs.values()])
        row = df[(df["method"] == method) & (df["step"] == "best")].iloc[0]
        assert row["success_mean"] == pytest.approx(statistics.mean(best), rel=1e-12)
        assert row["success_std_sample"] == pytest.approx(statistics.stdev(best), rel=1e-12)
        assert np.isnan(row["paper_mean"])  # the paper reports no best-evaluation numbers
    markdown = (sweep / "analysis" / "success_table.md").read_text()
    # PaCo's seeds peak at 50 (2M), 60 (2M) and 90 (1M): 66.7 ± 20.8; no paper column beside it
    assert "| final (2M) | paper final | best (at 1M–2M) |" in markdown
    assert "| PaCo | 5 | 3 | 65.0 ± 18.0 | 85.4 ± 4.5 | 66.7 ± 20.8 |" in markdown
    assert "| Multi-Task SAC | – | 2 | 35.0 ± 7.1 | 62.9 ± 8.0 | 35.0 ± 7.1 |" in markdown


def test_steps_without_a_near_evaluation_leave_the_run_out(sweep, capsys):
    write_run(sweep / "paco-short", "paco", 7, {500_000: 1.0})
    rc, _, _ = analyze(capsys, "--tables", "--runs", str(sweep), "--at-steps",
                       "5e5,1e6,1.08e6,1.5e6")
    assert rc == 0
    df = pd.read_csv(sweep / "analysis" / "success_table.csv", dtype={"step": str})
    paco = df[df["method"] == "PaCo"].set_index("step")
    assert paco.loc["500000", "n_seeds"] == 4 and paco.loc["1000000", "n_seeds"] == 3
    # eval_every is 200k: 1.08M takes the 1M evaluation, 1.5M is 500k from any.
    assert paco.loc["1080000", "n_seeds"] == 3 and paco.loc["1080000", "env_steps_max"] == 1_000_000
    assert paco.loc["1500000", "n_seeds"] == 0 and np.isnan(paco.loc["1500000", "success_mean"])
    assert paco.loc["final", "n_seeds"] == 4 and paco.loc["final", "env_steps_min"] == 500_000
    markdown = (sweep / "analysis" / "success_table.md").read_text()
    # The header names the evaluation that stood in for 1.08M; a cell over fewer seeds than
    # its row's four says how many.
    assert "| 1M | paper 1M | 1.08M (at 1M) | paper 1.08M | 1.5M |" in markdown
    assert ("| PaCo | 5 | 4 | 35.0 ± 43.6 | – | 50.0 ± 36.1 (n=3) | 30.5 ± 9.5 | "
            "50.0 ± 36.1 (n=3) | – | – | – | 73.8 ± 22.9 |") in markdown


def test_relative_and_absolute_run_paths_together(sweep, capsys, monkeypatch):
    monkeypatch.chdir(sweep.parent)
    rc, printed, err = analyze(capsys, "--tables", "--runs", "sweep/paco-s0", str(sweep / "paco-s1"))
    assert rc == 0 and err == ""
    assert printed[0] == str(sweep / "analysis" / "success_table.md")


@pytest.mark.parametrize("row, message", [
    ("abc,1,0.5", "env_steps in data row 4 is 'abc', not a number"),
    ("1000,1,x", "mean_success in data row 4 is 'x', not a number"),
    ("1000,1,0.5,7,8", "is not a readable CSV"),
])
def test_malformed_metrics_is_a_one_line_error(sweep, capsys, row, message):
    metrics = sweep / "paco-s0" / "metrics.csv"
    metrics.write_text(metrics.read_text() + row + "\n")
    rc, _, err = analyze(capsys, "--tables", "--runs", str(sweep))
    one_line_error(rc, err, message)


def test_mixed_benchmarks_give_one_table_each(sweep, capsys):
    write_run(sweep / "custom", "paco", 0, {1000: 0.5}, tasks=("reach-v3", "push-v3"))
    write_run(sweep / "fixed", "paco", 0, {1000: 0.25}, goals="fixed")
    rc, _, err = analyze(capsys, "--tables", "--curves", "--runs", str(sweep))
    assert rc == 0
    assert "runs cover 3 settings" in err and "one table per setting" in err
    markdown = (sweep / "analysis" / "success_table.md").read_text()
    assert [line for line in markdown.splitlines() if line.startswith("## ")] == [
        "## MT10, fixed goals", "## MT10, random goals", "## custom (reach, push), random goals"]
    assert "| PaCo | 5 | 1 | 25.0 | 93.3 ± 5.8 |" in markdown  # Table 4 beside MT10-fixed
    curves = sorted((sweep / "analysis").glob("curves_*"))
    assert len(curves) == 6
    for path in curves:
        check_file(path)


def test_per_task_curves_are_for_small_task_sets(tmp_path, capsys):
    write_run(tmp_path / "runs" / "mt50", "paco", 0, {1000: 0.5}, tasks=tuple(BENCHMARKS["mt50"]))
    rc, printed, err = analyze(capsys, "--curves", "--runs", str(tmp_path / "runs"))
    assert rc == 0 and "MT50, random goals has 50 tasks; per-task curves are drawn for up to 10" in err
    assert [Path(p).name for p in printed] == ["curves_mt50-random.png", "curves_mt50-random.pdf"]


def test_no_runs_found(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    rc, _, err = analyze(capsys, "--tables", "--runs", str(tmp_path / "empty"))
    one_line_error(rc, err, "no runs found in")


def test_run_without_metrics(sweep, capsys):
    (sweep / "paco-s1" / "metrics.csv").unlink()
    rc, _, err = analyze(capsys, "--curves", "--runs", str(sweep))
    one_line_error(rc, err, "has no metrics.csv")


def test_extend_folders_in_a_sweep_are_skipped(sweep, capsys):
    extended = sweep / "paco-s0-extended"
    shutil.copytree(sweep / "paco-s0", extended)
    (extended / "metrics.csv").unlink()
    (extended / "extension.json").write_text("{}")
    rc, _, err = analyze(capsys, "--tables", "--runs", str(sweep))
    assert rc == 0 and f"note: skipping {extended}: a `paco extend` folder" in err


def test_bad_steps_and_no_view(sweep, capsys):
    rc, _, err = analyze(capsys, "--tables", "--runs", str(sweep), "--at-steps", "1M")
    one_line_error(rc, err, "--at-steps expects")
    rc, _, err = analyze(capsys, "--runs", str(sweep))
    one_line_error(rc, err, "choose a view")


def paper_rows() -> list[dict[str, str]]:
    with open(DATA_DIR / "reference_results.csv") as f:
        return list(csv.DictReader(f))


def markdown_cells(path: Path) -> dict[str, dict[str, str]]:
    """A Markdown table as {first cell: {header: cell}}."""
    lines = [line for line in path.read_text().splitlines() if line.startswith("|")]
    split = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
    header, body = split[0], split[2:]
    return {row[0]: dict(zip(header, row, strict=True)) for row in body}


def test_data_files_hold_the_papers_headline_numbers():
    df = pd.read_csv(DATA_DIR / "reference_results.csv")

    def row(table: int, benchmark: str, goals: str, method: str, steps: float | None) -> list:
        r = df[(df["table"] == table) & (df["benchmark"] == benchmark)
               & (df["goal_setting"] == goals) & (df["method"] == method)]
        r = r[r["total_env_steps"].isna()] if steps is None else r[r["total_env_steps"] == steps]
        return r[["success_mean", "success_std"]].values.tolist()

    assert row(4, "MT10", "fixed", "PaCo", None) == [[93.3, 5.8]]  # Table 4
    assert row(4, "MT10", "fixed", "Multi-Task SAC", None) == [[84.5, 12.4]]
    assert row(6, "MT10", "random", "PaCo", 20_000_000) == [[85.4, 4.5]]  # Table 6
    assert row(5, "MT50", "random", "PaCo (K=20)", 100_000_000) == [[57.3, 1.3]]  # Table 5


@pytest.mark.skipif(not SHARED_PAPER.exists(), reason=f"no paper folder at {SHARED_PAPER}")
def test_data_files_are_the_papers():
    for name in ("reference_results.csv", "compositional_vectors_mt10_fixed.csv",
                 "hyperparameters.csv"):
        assert (DATA_DIR / name).read_bytes() == (SHARED_PAPER / name).read_bytes()


def test_mean_curve_interpolates_seeds_onto_shared_steps(tmp_path):
    from analysis.curves import mean_curve
    from analysis.loader import load_run

    a = load_run(write_run(tmp_path / "a", "paco", 0, {100: 0.1, 200: 0.5, 300: 0.9, 400: 1.0}))
    b = load_run(write_run(tmp_path / "b", "paco", 1, {150: 0.2, 300: 0.6}))
    steps, mean, std = mean_curve([a, b])
    np.testing.assert_array_equal(steps, [100, 150, 200, 300])  # up to the shorter run's end
    a_at = np.array([10.0, 30.0, 50.0, 90.0])  # run a, linear between its evaluations
    b_at = np.array([20.0, 20.0, 20.0 + 40.0 / 3.0, 60.0])  # held at its first value before it
    np.testing.assert_allclose(mean, (a_at + b_at) / 2)
    np.testing.assert_allclose(std, np.abs(a_at - b_at) / np.sqrt(2))  # ddof = 1
    _, one_mean, one_std = mean_curve([b])
    np.testing.assert_allclose(one_mean, [20.0, 60.0])
    assert np.isnan(one_std).all()


def test_paper_writes_every_file_with_the_csv_numbers(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    rc, printed, _ = analyze(capsys, "--paper")
    assert rc == 0
    expected = ["fig8b_pca.png", "fig8b_pca.pdf", "fig8b_pca.csv", "fig7_heatmap.png",
                "fig7_heatmap.pdf", "table6_curves.png", "table6_curves.pdf"]
    expected += [f"{t}.{s}" for t in ("table4", "table5", "table6", "hyperparameters")
                 for s in ("md", "tex")]
    assert printed == [f"paco-paper/{name}" for name in expected]
    for name in printed:
        check_file(tmp_path / name)

    out = tmp_path / "paco-paper"
    for row in paper_rows():
        table = markdown_cells(out / f"table{row['table']}.md")
        column = "Success rate (%)"
        if row["table"] == "6":
            column = f"{int(row['total_env_steps']) // 1_000_000}M"
        assert table[row["method"]][column] == f"{row['success_mean']} ± {row['success_std']}"
    # PaCo has no Table 6 numbers at 2M, 3M, 5M and 15M.
    assert [markdown_cells(out / "table6.md")["PaCo"][c] for c in ("2M", "3M", "5M", "15M")] == ["–"] * 4
    tex = (out / "table6.tex").read_text()
    assert r"PaCo & 30.5 $\pm$ 9.5 & -- & -- & -- & 71.0 $\pm$ 5.5 & -- & 85.4 $\pm$ 4.5 \\" in tex

    matrix = pd.read_csv(DATA_DIR / "compositional_vectors_mt10_fixed.csv", index_col="row")
    expected_coords = PCA(n_components=2).fit_transform(matrix.to_numpy().T)
    coords = pd.read_csv(out / "fig8b_pca.csv")
    assert list(coords["task"]) == [c.removesuffix("-v2") for c in matrix.columns]
    for i, column in enumerate(("pc1", "pc2")):
        sign = np.sign(coords[column].to_numpy() @ expected_coords[:, i])
        assert np.allclose(coords[column], sign * expected_coords[:, i])


TEMPLATE = Path(__file__).resolve().parents[1] / "results" / "continual" / "cpu5-paco" / "extension.json"
"""A committed ``paco extend`` report (PaCo on the cpu5 sequence): its first stage was solved in
the subspace, its second grew Φ."""
BASE_TASKS = ("reach-v3", "door-open-v3")
STAGES = (("drawer-close-v3", "subspace", 3, 3), ("window-open-v3", "grown", 3, 4),
          ("button-press-v3", "subspace-below-threshold", 4, 4))
"""Each stage's task, decision and K before and after it."""
SUCCESS = ((1.0, 0.8, None, None, None), (1.0, 0.8, 0.9, None, None),
           (0.9, 0.8, 0.6, 0.7, None), (0.9, 0.8, 0.6, 0.7, 0.2))
"""The forgetting matrix: every task's success after the base and after each stage."""


def extension_report() -> dict:
    """A complete report of STAGES on a base of BASE_TASKS, as JSON: TEMPLATE's, its stages
    remade from its subspace stage and its grown one with the tasks, decisions, K and success
    above (the old tasks' check and the sequence metrics to match), and no policy floats, as
    reports before they were recorded."""
    record = read_record(TEMPLATE)
    tasks = (*BASE_TASKS, *(task for task, *_ in STAGES))
    stages = []
    for i, (task, decision, k_before, k_after) in enumerate(STAGES):
        like = record.stages[1 if decision == "grown" else 0]
        old = tasks[:len(BASE_TASKS) + i]
        check = replace(like.old_tasks, success_before={t: SUCCESS[i][j] for j, t in enumerate(old)},
                        success_after={t: SUCCESS[i + 1][j] for j, t in enumerate(old)})
        stages.append(replace(like, task=task, decision=decision, k_before=k_before,
                              k_after=k_after, policy_floats=None, success=SUCCESS[i + 1][len(old)],
                              old_tasks=check))
    labels = ("base", *tasks[len(BASE_TASKS):])
    metrics = sequence_metrics(list(tasks), list(labels), [list(row) for row in SUCCESS])
    return replace(record, base_tasks=BASE_TASKS, base_policy_floats=None,
                   new_tasks=labels[1:], stages=tuple(stages),
                   forgetting_matrix=ForgettingMatrix(tasks, labels, SUCCESS),
                   metrics=SequenceMetrics(**metrics)).to_json()


def write_report(folder: Path, report: dict) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "extension.json").write_text(json.dumps(report))
    return folder


def test_the_fixture_is_a_complete_report_its_record_writes_back():
    report = extension_report()
    assert ExtensionRecord.from_json(report).to_json() == report
    assert [s["success"] for s in report["stages"]] == [0.9, 0.7, 0.2]
    assert report["stages"][2]["old_tasks"]["success_after"] == {
        "reach-v3": 0.9, "door-open-v3": 0.8, "drawer-close-v3": 0.6, "window-open-v3": 0.7}


def test_continual_views(tmp_path, capsys):
    run = write_report(tmp_path / "extended", extension_report())
    (run / "checkpoints").mkdir()
    rc, printed, _ = analyze(capsys, "--continual", str(run / "checkpoints"))
    assert rc == 0
    names = [Path(p).name for p in printed]
    assert names == ["forgetting.png", "forgetting.pdf", "forgetting.csv", "groups.png", "groups.pdf",
                     "new_tasks.png", "new_tasks.pdf", "metrics.md", "metrics.csv"]
    for path in printed:
        check_file(Path(path))
    table = pd.read_csv(run / "analysis" / "forgetting.csv", index_col=0)
    assert list(table.index) == ["base", "drawer-close-v3", "window-open-v3", "button-press-v3"]
    assert table.loc["window-open-v3", "drawer-close-v3"] == 60.0
    assert np.isnan(table.loc["drawer-close-v3", "window-open-v3"])

    # Continual World's metrics: forgetting = success at the end of the task's own stage (the
    # base's for a base task) minus success after the last stage.
    metrics = pd.read_csv(run / "analysis" / "metrics.csv", index_col="task")
    assert metrics.loc["reach-v3", "learned_in"] == "base"
    assert metrics.loc["reach-v3", "forgetting"] == pytest.approx(1.0 - 0.9)
    assert metrics.loc["door-open-v3", "forgetting"] == pytest.approx(0.0)
    assert metrics.loc["drawer-close-v3", "forgetting"] == pytest.approx(0.9 - 0.6)
    assert metrics.loc["button-press-v3", "forgetting"] == pytest.approx(0.0)
    text = (run / "analysis" / "metrics.md").read_text()
    assert f"Average success after the last stage: {(0.9 + 0.8 + 0.6 + 0.7 + 0.2) / 5:.2f}" in text
    assert "| window-open-v3 | 4 | – |" in text  # K after each stage; floats unknown to this report


def test_sequence_metrics_match_continual_worlds_definitions():
    from continual.report import sequence_metrics

    m = sequence_metrics(["a", "b", "c"], ["base", "b", "c"],
                         [[0.5, None, None], [0.4, 1.0, None], [0.3, 0.2, 0.9]])
    assert m["forgetting"] == pytest.approx({"a": 0.2, "b": 0.8, "c": 0.0})
    assert m["average_success"] == pytest.approx((0.3 + 0.2 + 0.9) / 3)
    assert m["mean_forgetting"] == pytest.approx(1.0 / 3)


def test_two_reports_side_by_side(tmp_path, capsys):
    """PaCo and the fine-tuning baseline on one sequence: both forgetting matrices in one
    figure, and a table of both methods' metrics."""
    runs = {}
    for name, method, drop in (("seq-paco", "paco", 0.0), ("seq-finetune", "finetune", 0.5)):
        report = extension_report()
        report["options"] |= {"method": method, "search_steps": 200, "grow_steps": 400}
        report["base_policy_floats"] = 1000
        for i, stage in enumerate(report["stages"]):
            stage["policy_floats"] = 1000 + 300 * (stage["k_after"] - 3) + i
        report["forgetting_matrix"]["success"][-1][0] -= drop  # reach forgotten by finetune
        runs[name] = write_report(tmp_path / name, report)
    rc, _, err = analyze(capsys, "--continual", str(runs["seq-paco"]), str(runs["seq-finetune"]))
    one_line_error(rc, err, "2 reports are compared side by side in --out DIR")

    out = tmp_path / "both"
    rc, printed, _ = analyze(capsys, "--continual", str(runs["seq-paco"]),
                             str(runs["seq-finetune"]), "--out", str(out))
    assert rc == 0
    for name in ("comparison_forgetting.png", "comparison_new_tasks.png", "comparison.md",
                 "seq-paco/forgetting.png", "seq-finetune/metrics.md"):
        assert str(out / name) in printed
        check_file(out / name)
    table = markdown_cells(out / "comparison.md")
    assert [table["forgetting: reach"][k] for k in ("seq-paco (paco)", "seq-finetune (finetune)")] \
        == ["0.10", "0.60"]
    assert table["K after the last stage"]["seq-paco (paco)"] == "4"
    assert table["policy floats after the last stage"]["seq-finetune (finetune)"] == "1,302"


def point(steps: int, success: float) -> dict:
    """One evaluation of a stage's curve as a report holds it."""
    return CurvePoint(steps, success, 100.0 * success, (0.0, 0.0, 0.0, 1.0)).to_json()


def test_new_task_curves_read_search_and_growth_and_draw_references_from_runs(tmp_path, capsys):
    from analysis.continual import growth_start
    from analysis.loader import load_extension

    report = extension_report()
    report["options"] |= {"search_steps": 200, "grow_groups": 1, "grow_steps": 400}
    report["stages"][1]["search"] |= {"steps": 200, "curve": [point(0, 0.0), point(200, 0.1)]}
    report["stages"][1]["growth"] |= {"steps": 400, "curve": [point(200, 0.0), point(600, 0.7)]}
    run = write_report(tmp_path / "extended", report)
    ext = load_extension(run)
    assert ext.budget == 600
    grown = ext.stages[1]
    assert grown.curve == [(0, 0.0), (200, 0.1), (200, 0.0), (600, 0.7)]  # growth's last at 200
    assert grown.growth is not None and growth_start(grown) == 200
    assert ext.stages[0].curve == [(0, 1.0)] and ext.stages[0].growth is None  # held at step 0

    ref = tmp_path / "scratch-window-open"  # a one-task run: window-open from scratch
    ref.mkdir()
    config = TrainConfig(env=EnvConfig(tasks=("window-open-v3",)))
    (ref / "config.json").write_text(json.dumps({"config": to_dict(config),
                                                 "tasks": ["window-open-v3"]}))
    (ref / "metrics.csv").write_text("env_steps,mean_success,success_window-open-v3\n"
                                     "300,0.0,0.0\n600,0.5,0.5\n")
    figures = {}
    for name, extra in (("alone", []), ("with-reference", ["--runs", str(ref)])):
        rc, printed, _ = analyze(capsys, "--continual", str(run), "--out", str(tmp_path / name),
                                 *extra)
        assert rc == 0
        figure = tmp_path / name / "new_tasks.png"
        assert str(figure) in printed
        check_file(figure)
        figures[name] = figure.read_bytes()
    assert figures["alone"] != figures["with-reference"]  # the reference is drawn

    report["stages"][1]["growth"]["curve"][0]["steps"] = "late"
    write_report(run, report)
    rc, _, err = analyze(capsys, "--continual", str(run))
    one_line_error(rc, err, "stages[1] has a value of the wrong type")


def test_grown_groups_follow_a_chain_of_extensions(tmp_path, capsys):
    from analysis.loader import trained_groups

    runs = {name: tmp_path / name for name in ("base", "ext1", "ext2")}
    for run in runs.values():
        (run / "checkpoints").mkdir(parents=True)
        (run / "config.json").write_text("{}")
        (run / "checkpoints" / "step_000000000001.ckpt").write_bytes(b"")
    for name, base, k in (("ext1", "base", 2), ("ext2", "ext1", 4)):
        report = extension_report()
        report["stages"][0]["k_before"] = k
        report["base_checkpoint"] = str(runs[base] / "checkpoints" / "step_000000000001.ckpt")
        write_report(runs[name], report)
    assert trained_groups(runs["base"]) is None
    assert trained_groups(runs["ext1"]) == 2
    assert trained_groups(runs["ext2"]) == 2  # ext1's groups were grown too
    shutil.rmtree(runs["ext1"])
    assert trained_groups(runs["ext2"]) == 4
    assert "which is gone; groups it may have grown are not marked" in capsys.readouterr().err


def _drop_growth_step(report: dict) -> None:
    del report["stages"][1]["growth"]["curve"][0]["steps"]


def _rows_of_unequal_length(report: dict) -> None:
    report["forgetting_matrix"]["success"][1].pop()


def _success_above_one(report: dict) -> None:
    report["forgetting_matrix"]["success"][3][4] = 1.5


@pytest.mark.parametrize(("spoil", "message"), [
    (lambda r: r["stages"][1].pop("k_after"), "stages[1] has no 'k_after'"),
    (_drop_growth_step, "stages[1] has no 'steps'"),
    (lambda r: r.pop("forgetting_matrix"), "the report has no 'forgetting_matrix'"),
    (lambda r: r["forgetting_matrix"].pop("success"), "forgetting_matrix has no 'success'"),
    (lambda r: r.pop("eval_seed"), "is not a readable extension report: it has no 'eval_seed'"),
    (lambda r: r.pop("stages"), "has no 'stages' list"),
    (_rows_of_unequal_length, "forgetting_matrix.success has 4 rows of 4 or 5 values, expected "
                              "4 stages × 5 tasks"),
    (_success_above_one, "success values must be fractions in [0, 1]"),
])
def test_continual_refuses_an_incomplete_report_naming_what_is_wrong(tmp_path, capsys, spoil, message):
    report = extension_report()
    spoil(report)
    write_report(tmp_path, report)
    rc, _, err = analyze(capsys, "--continual", str(tmp_path))
    one_line_error(rc, err, message)


def test_help_documents_every_flag(capsys):
    from paco.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices["analyze"]
    text = sub.format_help()
    for action in sub._actions:
        assert action.help, action.option_strings
        for flag in action.option_strings:
            assert flag in text
    for flag in ("--pca", "--heatmap", "--tables", "--curves", "--continual", "--paper", "--video",
                 "--all", "--out", "--checkpoint", "--runs", "--at-steps"):
        assert flag in text
    assert "ddof=1" in text and "./paco-paper/" in text
