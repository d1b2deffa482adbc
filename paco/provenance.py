"""What made a run: the versions of paco and of the libraries its results depend on, and
paco's git commit. config.json and every checkpoint record them."""

from __future__ import annotations

import functools
import platform
import subprocess
from importlib import metadata
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
"""The folder paco's source lies in: a clone's root, where records name paths from."""


def versions() -> dict[str, str]:
    """Versions of paco and of what its results depend on, with paco's git commit."""
    out = {"python": platform.python_version()}
    for pkg in ("paco", "torch", "metaworld", "mujoco", "gymnasium", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    out["paco_commit"] = source_commit() or "unknown"
    out["cpu"] = cpu_model()
    return out


@functools.cache
def cpu_model() -> str:
    """The CPU's model name (runs repeat exactly only on the same kind of CPU: BLAS kernels
    differ between vendors), from /proc/cpuinfo on Linux, else what the platform says."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.partition(":")[2].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


@functools.cache
def source_commit() -> str | None:
    """The git commit of the source tree this process imported paco from, ending in
    ``+dirty`` when tracked files differ from it; None when paco is not run from a git
    checkout of its own (an installed wheel). Read once: later edits are not what runs."""
    root = REPO_ROOT

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(root), *args], capture_output=True,
                                  text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    top = git("rev-parse", "--show-toplevel")
    if top is None or Path(top).resolve() != root:  # e.g. site-packages inside some repo
        return None
    head = git("rev-parse", "HEAD")
    dirty = git("status", "--porcelain", "--untracked-files=no")
    return None if head is None else head + ("+dirty" if dirty else "")


def portable_path(path: Path | str) -> str:
    """``path`` as a record names it: relative to the repository root when it lies inside it
    (so that a record reads the same on every clone and machine), else as given."""
    try:
        return Path(path).resolve().relative_to(REPO_ROOT).as_posix()
    except ValueError:
        return str(path)


def recorded_path(name: str) -> Path:
    """A path a record names: as it is when it exists from here, else from the repository
    root (where `portable_path` wrote it from)."""
    path = Path(name)
    return path if path.is_absolute() or path.exists() else REPO_ROOT / path
