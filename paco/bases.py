"""The trained bases shipped with paco in ``checkpoints/NAME/``: finding them (by name, and as
what a command uses when the user has no run of their own), keeping user runs out of them,
making one from a run, and checking what the repository holds.

They live in the repository's ``checkpoints/``; a wheel carries them as the package data
``paco/shipped/NAME/`` (pyproject.toml maps that package to ``checkpoints/``), and
`SHIPPED_ROOT` is that copy in a non-editable install, the repository's folder otherwise.

A shipped base is a run folder cut down to what the commands need: ``config.json``,
``metrics.csv``, one checkpoint without its replay buffer (the agent's weights, W, α, the
optimisers and the random state, so ``paco train --resume NAME --run-dir DIR`` continues it)
and ``manifest.json``: the command and commit that trained it, its steps, seed, goals and
episode length, how many resumes it took, its success table measured by ``paco eval`` on 50
planned episodes per task, and the checkpoint file's SHA-256.

Developers ship or update a base with::

    python -m paco.bases ship RUN_DIR --name transfer --command "paco train ..." \\
        --description "..."

check every shipped file with ``python -m paco.bases verify``, and rewrite the table of
checkpoints/README.md with ``python -m paco.bases table``. ``python -m paco.bases park RUN_DIR``
keeps an unfinished run the same way in ``checkpoints/in-progress/NAME`` (no manifest, no
evaluation), so that a later session continues it from what the repository holds.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
from pathlib import Path
from typing import Any

from paco.checkpoint import (
    SUFFIX,
    atomic_write_bytes,
    checkpoint_file,
    newest_valid_checkpoint,
    read_checkpoint,
    run_checkpoints,
    save_step_checkpoint,
)
from paco.config import EVAL_SEED
from paco.errors import PacoError
from paco.evaluate import distinct_episodes
from paco.helptext import plain_text
from paco.run_folder import DEFAULT_ROOT, atomic_write_json, copy_run_files, read_run_config

_PACKAGED = Path(__file__).resolve().parent / "shipped"
"""The bases a wheel carries (absent from the repository, whose own copy is `_REPOSITORY`)."""
_REPOSITORY = Path(__file__).resolve().parents[1] / "checkpoints"
SHIPPED_ROOT = _PACKAGED if _PACKAGED.is_dir() else _REPOSITORY
"""Where the bases shipped with paco live: ``NAME/`` each, a run folder with a `MANIFEST_FILE`."""
MANIFEST_FILE = "manifest.json"
"""In a shipped base's folder: what made it and how it scores."""
DEFAULT_BASE = "transfer"
"""The shipped base the commands use when the user has no run of their own."""

# finding them

def shipped_base(name: str) -> Path | None:
    """The folder of the shipped base called ``name``, or None if paco ships none by that name."""
    folder = SHIPPED_ROOT / name
    plain = name and "/" not in name and name not in (".", "..")
    return folder if plain and (folder / MANIFEST_FILE).is_file() else None


def named(path: str | Path) -> Path:
    """``path``, or the shipped base it names when no such file or folder exists here."""
    path = Path(path)
    if path.exists():
        return path
    return shipped_base(str(path)) or path


def shipped_bases() -> list[str]:
    """The names of the bases shipped with paco."""
    return sorted(p.parent.name for p in SHIPPED_ROOT.glob(f"*/{MANIFEST_FILE}"))


def is_shipped(run_dir: Path) -> bool:
    """Whether a run folder is one of paco's shipped bases (it has a manifest)."""
    return (Path(run_dir) / MANIFEST_FILE).is_file()


def resolve_checkpoint(path: str | Path, best: bool = False) -> Path:
    """A checkpoint file, or a run folder meaning its newest checkpoint (with ``best``, its
    best one), or the short name of a shipped base (``transfer``). Every command and
    ``paco.load`` resolve what they are given here."""
    return checkpoint_file(named(path), best)


def load_checkpoint(path: str | Path, best: bool = False) -> tuple[dict[str, Any], Path]:
    """A verified checkpoint dict from what `resolve_checkpoint` takes, and its file."""
    file = resolve_checkpoint(path, best)
    return read_checkpoint(file), file


def latest_run(root: Path = DEFAULT_ROOT) -> Path:
    """The user's run folder under ``root`` whose newest checkpoint was written last (the
    shipped bases are not the user's runs)."""
    runs = {p.parent.parent for p in Path(root).glob(f"*/checkpoints/step_*{SUFFIX}")}
    runs = {r for r in runs if not is_shipped(r)}
    if not runs:
        raise PacoError(f"no checkpoints under {root}/; train one with `paco train` or pass --checkpoint")
    return max(runs, key=lambda r: run_checkpoints(r)[-1].stat().st_mtime)


def default_checkpoint(root: Path = DEFAULT_ROOT) -> Path:
    """What a command uses when no ``--checkpoint`` is given: the user's newest run under
    ``root`` (their own work comes first), else the shipped `DEFAULT_BASE`; one line on stderr
    says which."""
    try:
        run = latest_run(root)
    except PacoError:
        base = shipped_base(DEFAULT_BASE)
        if base is None:
            raise
        print(f"no run of your own under {root}/: using the shipped base {DEFAULT_BASE!r} "
              f"({base}; see checkpoints/README.md)", file=sys.stderr, flush=True)
        return base
    print(f"using your newest run, {run} (name --checkpoint {DEFAULT_BASE} for the shipped base)",
          file=sys.stderr, flush=True)
    return run


# keeping user runs out of them

def base_holding(path: Path) -> Path | None:
    """The shipped base whose folder ``path`` is or lies in, or None."""
    where = Path(path).resolve()
    for name in shipped_bases():
        folder = (SHIPPED_ROOT / name).resolve()
        if where == folder or folder in where.parents:
            return folder
    return None


def refuse_shipped(path: Path, option: str) -> None:
    """A one-line error if a run would write ``path`` inside a shipped base's folder."""
    base = base_holding(path)
    if base is not None:
        raise PacoError(f"{option} {path} is inside {base}, a base shipped with paco, which no "
                        f"run writes into; pick a folder of your own (e.g. checkpoints/NAME)")


# making and checking them

def _refuse_package(root: Path, command: str) -> None:
    """A one-line error if ``command`` would write under ``root`` inside an installed package:
    its bases are a read-only copy; the repository's are the ones to change."""
    where = Path(root).resolve()
    if where == _PACKAGED or _PACKAGED in where.parents:
        raise PacoError(f"python -m paco.bases {command} changes the bases in a clone of paco's "
                        f"repository, and this paco is an installed package ({_PACKAGED} holds "
                        "a read-only copy of them); run it in a clone")


SHIP_EPISODES = 50
"""Episodes per task of a shipped base's success table: all 50 goals of each task once."""
IN_PROGRESS_ROOT = SHIPPED_ROOT / "in-progress"
"""Where unfinished runs are parked between sessions, one folder below your own runs."""
SOLVED = 0.8
"""Success from which the manifest counts a task as solved (paco extend's default threshold)."""


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_manifest(folder: Path) -> dict[str, Any]:
    try:
        return json.loads((Path(folder) / MANIFEST_FILE).read_text())
    except (OSError, ValueError) as e:
        raise PacoError(f"cannot read {folder / MANIFEST_FILE}: {e}") from None


def _cut_down(run_dir: Path, staging: Path) -> tuple[dict[str, Any], dict[str, Any], Path]:
    """``run_dir``'s newest valid checkpoint without its buffer, config.json and metrics up to
    it, written into a fresh ``staging``; returns the checkpoint, the config record and the
    checkpoint file."""
    ckpt = newest_valid_checkpoint(run_dir)
    if ckpt is None:
        raise PacoError(f"{run_dir} has no valid checkpoint")
    shutil.rmtree(staging, ignore_errors=True)
    file = save_step_checkpoint(staging, {k: v for k, v in ckpt.items() if k != "buffer"})
    return ckpt, copy_run_files(run_dir, staging, ckpt["env_steps"]), file


def _replace(staging: Path, dest: Path) -> None:
    """Put the complete ``staging`` folder at ``dest``; an old ``dest`` goes only after."""
    old = dest.with_name(f".{dest.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if dest.exists():
        dest.rename(old)
    staging.rename(dest)
    shutil.rmtree(old, ignore_errors=True)


def park(run_dir: Path, name: str | None = None) -> Path:
    """Keep ``run_dir``'s newest checkpoint (without its buffer), config.json and metrics in
    ``checkpoints/in-progress/NAME`` (NAME: the run folder's name), replacing an older copy only
    once the new one is complete. ``paco train --resume checkpoints/in-progress/NAME --run-dir
    checkpoints/NAME`` continues it."""
    _refuse_package(IN_PROGRESS_ROOT, "park")
    run_dir = Path(run_dir)
    if is_shipped(run_dir):
        raise PacoError(f"{run_dir} is a base shipped with paco, not an unfinished run; park the "
                        "run folder that continues it")
    name = name or run_dir.resolve().name
    if not name.replace("-", "").replace("_", "").isalnum():
        raise PacoError(f"a parked run's name is letters, digits, - and _, not {name!r}")
    dest = IN_PROGRESS_ROOT / name
    if dest.resolve() == run_dir.resolve():
        raise PacoError(f"{run_dir} is already the parked copy; park the run folder it continues")
    staging = IN_PROGRESS_ROOT / f".{name}.staging"
    _cut_down(run_dir, staging)
    _replace(staging, dest)
    return dest


def ship(run_dir: Path, name: str, command: str, description: str,
         episodes: int = SHIP_EPISODES, init_noise: float | None = None) -> Path:
    """Make (or replace) the shipped base ``name`` from ``run_dir``'s newest checkpoint, measure
    it as ``paco eval --episodes EPISODES`` does, and write its manifest. The old base, if
    any, is replaced only once the new one is complete."""
    from paco.policy import evaluate_policy, load  # paco.policy imports this module

    _refuse_package(SHIPPED_ROOT, "ship")
    if not name.replace("-", "").isalnum():
        raise PacoError(f"a base's name is letters, digits and dashes, not {name!r}")
    saved = read_run_config(Path(run_dir))
    noise = saved.eval_init_noise if init_noise is None else init_noise
    if episodes > 1 and distinct_episodes(episodes, saved.env.goals, noise) == 1:
        raise PacoError(f"{run_dir} has fixed goals and no start offset, so its {episodes} "
                        f"evaluation episodes would be one episode {episodes} times; pass "
                        "--init-noise 0.01 (the hand's start moved by up to 1 cm) to measure it "
                        "on distinct episodes")
    staging = SHIPPED_ROOT / f".{name}.staging"
    ckpt, record, file = _cut_down(Path(run_dir), staging)

    result = evaluate_policy(load(file), episodes, EVAL_SEED, init_noise)
    cfg = record["config"]
    noise = f" --init-noise {result.init_noise:g}" if result.init_noise else ""
    manifest = {
        "name": name,
        "description": description,
        "tasks": ckpt["tasks"],
        "solves": [t for t, s in zip(ckpt["tasks"], result.success, strict=True) if s >= SOLVED],
        "does_not_solve": [t for t, s in zip(ckpt["tasks"], result.success, strict=True)
                           if s < SOLVED],
        "command": command,
        "commit": ckpt["versions"].get("paco_commit", "unknown"),
        "env_steps": ckpt["env_steps"],
        "total_steps": cfg["total_steps"],
        "finished": ckpt["env_steps"] >= cfg["total_steps"],
        "continue_with": f"paco train --resume {name} --run-dir checkpoints/{name}-more",
        "seed": record["seed"],
        "goals": cfg["env"]["goals"],
        "episode_length": cfg["env"]["episode_length"],
        "reward_version": cfg["env"]["reward_version"],
        "drawer_open_weights": cfg["env"].get("drawer_open_weights", [1.0, 1.0]),
        "resumes": len(record.get("resumed", [])),
        "continued_from": record.get("forked_from", []),
        "evaluation": {
            "command": f"paco eval --checkpoint {name} --episodes {episodes} --seed "
                       f"{EVAL_SEED}{noise} --json",
            **result.to_json(),
        },
        "file": str(file.relative_to(staging)),
        "sha256": sha256(file),
        "bytes": file.stat().st_size,
        "versions": ckpt["versions"],
    }
    atomic_write_json(staging / MANIFEST_FILE, manifest)
    dest = SHIPPED_ROOT / name
    _replace(staging, dest)
    return dest


def verify(name: str) -> dict[str, Any]:
    """Check a shipped base: one checkpoint, the one its manifest names, with its SHA-256."""
    folder = shipped_base(name)
    if folder is None:
        raise PacoError(f"no shipped base named {name!r}")
    manifest = read_manifest(folder)
    files = run_checkpoints(folder)
    if [f.relative_to(folder) for f in files] != [Path(manifest["file"])]:
        raise PacoError(f"{folder} should hold exactly {manifest['file']}, and holds "
                        f"{[str(f.relative_to(folder)) for f in files]}")
    if sha256(folder / manifest["file"]) != manifest["sha256"]:
        raise PacoError(f"{folder / manifest['file']} does not match its manifest's SHA-256")
    return manifest


def readme_table() -> str:
    """The shipped bases as a Markdown table, for checkpoints/README.md."""
    rows = ["| base | tasks: success (episodes per task) | solves | env steps | goals, episode | "
            "resumes | file |",
            "|---|---|---|---|---|---|---|"]
    for name in shipped_bases():
        m = read_manifest(SHIPPED_ROOT / name)
        ev = m["evaluation"]
        scores = ", ".join(f"{t.removesuffix('-v3')} {s:.2f}" for t, s in ev["success"].items())
        rows.append(f"| `{name}` | {scores} ({ev['episodes']}, {ev['distinct_episodes']} distinct) | "
                    f"{', '.join(t.removesuffix('-v3') for t in m['solves']) or 'none'} | "
                    f"{m['env_steps']:,} of {m['total_steps']:,} | {m['goals']}, "
                    f"{m['episode_length']} steps | "
                    f"{m['resumes']} | {m['bytes'] / 2**20:.1f} MiB |")
    return "\n".join(rows)


TABLE_START, TABLE_END = "<!-- bases table: python -m paco.bases table -->", "<!-- end of table -->"


def write_readme_table(readme: Path | None = None) -> Path:
    """Put `readme_table` between its markers in checkpoints/README.md."""
    if readme is None:
        _refuse_package(SHIPPED_ROOT, "table")
        readme = SHIPPED_ROOT / "README.md"
    text = readme.read_text()
    head, _, rest = text.partition(TABLE_START)
    _, _, tail = rest.partition(TABLE_END)
    if not rest:
        raise PacoError(f"{readme} has no line {TABLE_START}")
    atomic_write_bytes(readme, f"{head}{TABLE_START}\n{readme_table()}\n{TABLE_END}{tail}".encode())
    return readme


def build_parser() -> argparse.ArgumentParser:
    """``python -m paco.bases``'s parser: ship, park, verify and table."""
    parser = argparse.ArgumentParser(prog="python -m paco.bases",
                                     description=plain_text(__doc__.split("\n\n")[0]))
    sub = parser.add_subparsers(dest="what", required=True)
    s = sub.add_parser("ship", help="make or replace a shipped base from a run folder")
    s.add_argument("run_dir", type=Path, help="the run folder whose newest checkpoint to ship")
    s.add_argument("--name", required=True,
                   help="the base's name, letters, digits and dashes: it goes to checkpoints/NAME/")
    s.add_argument("--command", required=True, help="the command(s) that trained the run")
    s.add_argument("--description", required=True,
                   help="what the base is, for the manifest and checkpoints/README.md's table")
    s.add_argument("--episodes", type=int, default=SHIP_EPISODES,
                   help=f"episodes per task of the manifest's success table (default: "
                        f"{SHIP_EPISODES}, each goal once)")
    s.add_argument("--init-noise", type=float, metavar="METRES",
                   help="offset of the hand's start in those episodes, as paco eval --init-noise "
                        "(default: the run's eval_init_noise; a fixed-goal run at 0 needs one)")
    s = sub.add_parser("park", help="keep an unfinished run in checkpoints/in-progress/")
    s.add_argument("run_dir", type=Path, help="the unfinished run folder to keep")
    s.add_argument("--name", help="the parked folder's name (default: the run folder's)")
    sub.add_parser("verify", help="check every shipped base's file against its manifest")
    sub.add_parser("table", help="write the shipped bases' table into checkpoints/README.md")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.what == "ship":
            dest = ship(args.run_dir, args.name, args.command, args.description, args.episodes,
                        args.init_noise)
            print(json.dumps(read_manifest(dest)["evaluation"], indent=2))
            print(f"shipped {dest}")
        elif args.what == "park":
            dest = park(args.run_dir, args.name)
            ckpt = run_checkpoints(dest)[-1]
            print(f"parked {ckpt} ({ckpt.stat().st_size / 2**20:.1f} MiB, no buffer); continue "
                  f"with `paco train --resume {dest} --run-dir checkpoints/{dest.name} --steps N`")
        elif args.what == "verify":
            for name in shipped_bases():
                m = verify(name)
                print(f"{name}: {m['file']} sha256 {m['sha256'][:12]}... ok")
        else:
            print(f"wrote {write_readme_table()}")
    except PacoError as e:
        print(f"python -m paco.bases: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
