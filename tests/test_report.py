"""`paco analyze --report`: results/README.md's generated blocks against the committed records."""

import csv
import json
import re
import shutil

import pytest

from analysis import report
from paco.cli import main
from paco.errors import PacoError

PAGE = report.ROOT / report.PAGE


def copy_page(tmp_path):
    page = tmp_path / "README.md"
    shutil.copy(PAGE, page)
    return page


def change_digit_in(page, name):
    """Change the first digit inside block ``name`` of ``page`` by one (9 becomes 8)."""
    lines = page.read_text().splitlines(keepends=True)
    block = next(b for b in report.find_blocks(lines) if b.name == name)
    for i in range(block.start, block.end):
        found = re.search(r"\d", lines[i])
        if found:
            digit = int(found.group())
            new = str(digit - 1 if digit == 9 else digit + 1)
            lines[i] = lines[i][:found.start()] + new + lines[i][found.end():]
            page.write_text("".join(lines))
            return
    raise AssertionError(f"block {name} holds no digit")


def test_the_committed_page_matches_its_records(capsys):
    assert report.run(check=True) == 0
    assert capsys.readouterr().out == ""


def test_every_block_has_a_builder_and_the_page_has_every_builder():
    names = [b.name for b in report.find_blocks(PAGE.read_text().splitlines(keepends=True))]
    assert sorted(names) == sorted(report.BUILDERS)


@pytest.mark.parametrize("name", ["transfer-run", "growth-summary"])
def test_one_changed_digit_fails_the_check_naming_its_block(tmp_path, capsys, name):
    page = copy_page(tmp_path)
    change_digit_in(page, name)
    code = main(["analyze", "--report", str(page), "--check"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert code == 2
    assert len(lines) == 1 and f"block {name} " in lines[0]


def test_rewrite_restores_the_block_and_leaves_the_prose(tmp_path):
    page = copy_page(tmp_path)
    change_digit_in(page, "transfer-base")
    prose = page.read_text().replace("It is not the paper's reward", "It is not quite the paper's reward")
    page.write_text(prose)
    assert report.run(page) == 0
    assert page.read_text() == PAGE.read_text().replace("It is not the paper's reward",
                                                        "It is not quite the paper's reward")
    assert report.run(page, check=True) == 0


def test_a_missing_record_is_a_one_line_error_naming_it(tmp_path):
    shutil.copytree(report.ROOT / "checkpoints/in-progress/transfer-w0416", tmp_path / "run",
                    ignore=shutil.ignore_patterns("*.ckpt"))
    root = tmp_path / "repo"
    (root / "checkpoints/in-progress").mkdir(parents=True)
    shutil.move(tmp_path / "run", root / "checkpoints/in-progress/transfer-w0416")
    with pytest.raises(PacoError) as caught:
        report.build("transfer-run", report.Records(root))
    message = str(caught.value)
    assert "\n" not in message
    assert "transfer-run" in message and "checkpoints/transfer/manifest.json" in message


def test_a_block_without_an_end_or_a_builder_is_refused(tmp_path):
    page = tmp_path / "README.md"
    page.write_text("text\n<!-- report:begin software -->\nbody\n")
    with pytest.raises(PacoError, match="software.*no <!-- report:end -->"):
        report.run(page, check=True)
    page.write_text("<!-- report:begin no-such-table -->\n<!-- report:end -->\n")
    with pytest.raises(PacoError, match="no-such-table.*has no builder"):
        report.run(page, check=True)


def test_the_run_table_counts_drawer_open_successes_from_the_metrics():
    """The transfer-run block's drawer-open count is the metrics' evaluations at success after
    the change of reward, counted here straight from the CSV."""
    run = report.ROOT / "checkpoints/in-progress/transfer-w0416"
    fork = next(f for f in json.loads((run / "config.json").read_text())["forked_from"] if "changed" in f)
    with open(run / "metrics.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f)
                if r["success_drawer-open-v3"] and float(r["env_steps"]) > fork["env_steps"]]
    hits = sum(float(r["success_drawer-open-v3"]) >= 0.8 for r in rows)
    body = report.build("transfer-run", report.Records(report.ROOT))
    assert f"| drawer-open | {hits} of {len(rows)} |" in body
