"""The trained bases shipped with paco in ``checkpoints/NAME/``: making one from a run, and
checking what the repository holds.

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
    MANIFEST_FILE,
    SHIPPED_ROOT,
    atomic_write_bytes,
    atomic_write_json,
    newest_valid_checkpoint,
    run_checkpoints,
    save_step_checkpoint,
    shipped_base,
    shipped_bases,
)
from paco.config import EVAL_SEED
from paco.errors import PacoError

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
    from paco.run_folder import copy_run_files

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
    run_dir = Path(run_dir)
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
    from paco.policy import evaluate_policy, load

    if not name.replace("-", "").isalnum():
        raise PacoError(f"a base's name is letters, digits and dashes, not {name!r}")
    from paco.evaluate import distinct_episodes
    from paco.run_folder import read_run_config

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
    readme = readme or SHIPPED_ROOT / "README.md"
    text = readme.read_text()
    head, _, rest = text.partition(TABLE_START)
    _, _, tail = rest.partition(TABLE_END)
    if not rest:
        raise PacoError(f"{readme} has no line {TABLE_START}")
    atomic_write_bytes(readme, f"{head}{TABLE_START}\n{readme_table()}\n{TABLE_END}{tail}".encode())
    return readme


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m paco.bases", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    s = sub.add_parser("ship", help="make or replace a shipped base from a run folder")
    s.add_argument("run_dir", type=Path)
    s.add_argument("--name", required=True)
    s.add_argument("--command", required=True, help="the command(s) that trained the run")
    s.add_argument("--description", required=True)
    s.add_argument("--episodes", type=int, default=SHIP_EPISODES)
    s.add_argument("--init-noise", type=float)
    s = sub.add_parser("park", help="keep an unfinished run in checkpoints/in-progress/")
    s.add_argument("run_dir", type=Path)
    s.add_argument("--name", help="the parked folder's name (default: the run folder's)")
    sub.add_parser("verify", help="check every shipped base's file against its manifest")
    sub.add_parser("table", help="write the shipped bases' table into checkpoints/README.md")
    args = parser.parse_args(argv)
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
