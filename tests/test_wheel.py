"""paco as a user who installs it as a package gets it: the wheel built from the project's
files, installed into a fresh venv, runs the README's two no-training lines from an empty folder
on the base the wheel carries.

The venv gets the wheel alone (``--no-deps``); torch and the other dependencies come from this
environment's site-packages, listed in a .pth file, so nothing is downloaded. Such a listed
folder's own .pth files are not run, so an editable paco installed there stays out of sight.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from paco.bases import MANIFEST_FILE, read_manifest, shipped_bases

REPO = Path(__file__).resolve().parents[1]
SOURCES = ("paco", "continual", "analysis")


def copy_project(dest: Path) -> None:
    """The files a build reads, in a fresh folder: building in the repository would mix in
    whatever an older build left in its build/. Of checkpoints/, the bases and the README (the
    user's own runs, possibly GBs, stay behind)."""
    dest.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, dest / name)
    for package in SOURCES:
        shutil.copytree(REPO / package, dest / package,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    (dest / "checkpoints").mkdir()
    for name in shipped_bases():
        shutil.copytree(REPO / "checkpoints" / name, dest / "checkpoints" / name)


def add_user_runs(checkpoints: Path) -> list[str]:
    """Folders like a developer's own runs beside the bases; the wheel must leave them out."""
    runs = [checkpoints / "mine", checkpoints / "in-progress" / "parked"]
    for run in runs:
        (run / "checkpoints").mkdir(parents=True)
        for name in ("config.json", "metrics.csv", "checkpoints/step_000000000100.ckpt"):
            (run / name).write_text("a user's file\n")
    return [run.name for run in runs]


def build_wheel(project: Path, dist: Path) -> Path:
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(project), "--no-deps",
                    "--no-build-isolation", "--quiet", "-w", str(dist)], check=True)
    [wheel] = dist.glob("paco-*.whl")
    return wheel


def fresh_venv(root: Path, wheel: Path) -> Path:
    """A venv with the wheel installed and this environment's packages importable after its
    own; returns its bin/ folder."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True)
    python = root / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps",
                    "--no-index", "--quiet", str(wheel)], check=True)
    site = subprocess.run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    outer = dict.fromkeys(sysconfig.get_paths()[k] for k in ("purelib", "platlib"))
    (Path(site) / "outer_environment.pth").write_text("".join(f"{p}\n" for p in outer))
    return root / "bin"


def test_a_non_editable_install_carries_the_shipped_bases_and_runs_the_readme(tmp_path):
    project = tmp_path / "project"
    copy_project(project)
    left_out = add_user_runs(project / "checkpoints")
    wheel = build_wheel(project, tmp_path / "dist")

    names = zipfile.ZipFile(wheel).namelist()
    modules = {str(p.relative_to(REPO)) for package in SOURCES for p in (REPO / package).rglob("*.py")
               if "__pycache__" not in p.parts}
    assert modules <= set(names), "every module of the source tree is in the wheel"
    for name in shipped_bases():
        manifest = read_manifest(REPO / "checkpoints" / name)
        assert {n for n in names if n.startswith(f"paco/shipped/{name}/")} == {
            f"paco/shipped/{name}/{file}"
            for file in (MANIFEST_FILE, "config.json", "metrics.csv", manifest["file"])}
    assert not [n for n in names if any(f"/{run}/" in n for run in left_out)]

    bin_dir = fresh_venv(tmp_path / "venv", wheel)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    work = tmp_path / "work"  # an empty folder: no checkpoints/ of the user's
    work.mkdir()

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(args, cwd=work, env=env, capture_output=True, text=True)

    where = run("python", "-c", "import paco, paco.bases; print(paco.__file__); "
                "print(paco.bases.SHIPPED_ROOT)").stdout.split()
    assert [Path(p).is_relative_to(tmp_path / "venv") for p in where] == [True, True], where
    shipped = Path(where[1])
    before = {p: p.read_bytes() for p in shipped.rglob("*") if p.is_file()}

    extend = run("paco", "extend", "--new-task", "drawer-close-v2")
    assert extend.returncode == 0, extend.stderr
    assert f"using the shipped base 'transfer' ({shipped / 'transfer'};" in extend.stderr
    assert "solved in the subspace" in extend.stdout
    [report] = (work / "checkpoints").glob("extend-transfer-drawer-close-*/extension.json")
    [stage] = json.loads(report.read_text())["stages"]
    assert stage["task"] == "drawer-close-v3" and stage["decision"] == "subspace"
    assert stage["success"] >= stage["threshold"] and stage["k_after"] == stage["k_before"]
    said = re.search(r"new task:\s+success (\d\.\d\d)", extend.stdout)
    assert said and float(said.group(1)) == pytest.approx(stage["success"], abs=0.005)

    analyze = run("paco", "analyze", "--pca")
    assert analyze.returncode == 0, analyze.stderr
    written = [work / line.strip() for line in analyze.stdout.splitlines() if line.strip()]
    pca = [p for p in written if p.name.startswith("pca_")]  # as printed, relative to work/
    assert pca and all(p.is_file() and p.stat().st_size > 0 for p in pca), analyze.stdout
    assert {p.parent for p in pca} == {report.parent / "analysis"}  # the extended run's W

    park = run("python", "-m", "paco.bases", "park", str(report.parent))
    assert park.returncode == 2 and "installed package" in park.stderr
    assert len(park.stderr.strip().splitlines()) == 1
    assert {p: p.read_bytes() for p in shipped.rglob("*") if p.is_file()} == before
