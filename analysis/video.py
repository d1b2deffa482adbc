"""One deterministic evaluation episode per task, rendered offscreen to MP4 or GIF.

Each frame carries the task name and whether the episode has succeeded yet. MuJoCo renders
through EGL where an NVIDIA GPU is present and through OSMesa otherwise; ``MUJOCO_GL``, when
set, wins. MP4 needs the ``imageio-ffmpeg`` package; GIF needs only Pillow.
"""

from __future__ import annotations

import ctypes.util
import importlib.util
import os
import shutil
import sys
from pathlib import Path

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from analysis.loader import Checkpoint
from paco.envs import make_render_env, resolve_task, short_name
from paco.errors import PacoError

FPS = 25
MAX_SIZE = 480
"""Meta-World models keep MuJoCo's default 640 × 480 offscreen buffer."""
_INSTALL = {
    "osmesa": ("OSMesa", "Debian's libosmesa6 package (apt-get install libosmesa6)"),
    "egl": ("EGL", "libegl1 and the NVIDIA driver, or libosmesa6 and set MUJOCO_GL=osmesa"),
}
_GOOD, _BAD = (0, 158, 115), (213, 94, 0)  # Okabe-Ito bluish green and vermillion


def backend() -> str:
    """The MuJoCo GL backend to use: ``MUJOCO_GL``, else EGL with a GPU, else OSMesa."""
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        return chosen
    return "egl" if Path("/dev/nvidia0").exists() or shutil.which("nvidia-smi") else "osmesa"


def problem() -> str | None:
    """What to install when no offscreen renderer is available, or None."""
    name = backend()
    if name in _INSTALL and ctypes.util.find_library(_INSTALL[name][0]) is None:
        library, package = _INSTALL[name]
        return f"offscreen rendering with MUJOCO_GL={name} needs lib{library}; install {package}"
    return None


def video_format(requested: str) -> str:
    """``mp4`` or ``gif``; ``auto`` is MP4 when imageio-ffmpeg is installed."""
    has_ffmpeg = importlib.util.find_spec("imageio_ffmpeg") is not None
    if requested == "auto":
        return "mp4" if has_ffmpeg else "gif"
    if requested == "mp4" and not has_ffmpeg:
        raise PacoError("MP4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg); "
                        "or use --video-format gif")
    return requested


def _caption(frame: np.ndarray, task: str, step: int, solved_at: int | None) -> np.ndarray:
    """The frame with a banner: task name on the left, success flag on the right."""
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    size = image.width
    font = ImageFont.load_default(size=max(11, size // 22))
    banner = int(size * 0.09)
    draw.rectangle((0, 0, size, banner), fill=(0, 0, 0))
    draw.text((6, banner // 2), f"{short_name(task)}  t={step}", font=font, fill="white",
              anchor="lm")
    flag, colour = (f"success (t={solved_at})", _GOOD) if solved_at else ("no success", _BAD)
    draw.text((size - 6, banner // 2), flag, font=font, fill=colour, anchor="rm")
    return np.asarray(image)


def _frame(env: gym.Env) -> np.ndarray:
    """One upright RGB frame; a GL failure becomes a one-line error saying what to install."""
    try:
        frame = env.render()
    except Exception as e:  # GL setups fail as ImportError, AttributeError, mujoco.FatalError...
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        hint = _INSTALL[backend()][1] if backend() in _INSTALL else "check MUJOCO_GL"
        raise PacoError(f"offscreen rendering failed with MUJOCO_GL={backend()} ({first}); "
                        f"install {hint}") from None
    return np.asarray(frame)[::-1]  # Meta-World's "corner" camera delivers rows bottom-up


def episode(ck: Checkpoint, task: str, size: int, seed: int) -> tuple[list[np.ndarray], bool]:
    """Frames of one deterministic episode of ``task`` and whether it succeeded."""
    cfg = ck.policy.config
    env = make_render_env(task, cfg.env, cfg.seed)
    renderer = env.unwrapped.mujoco_renderer  # type: ignore[attr-defined]
    renderer.width = renderer.height = size  # read when the offscreen context is first made
    try:
        obs, _ = env.reset(seed=seed)
        solved_at: int | None = None
        frames = [_caption(_frame(env), task, 0, None)]
        for step in range(1, cfg.env.episode_length + 1):
            obs, _, terminated, truncated, info = env.step(ck.policy.act(obs, task))
            if solved_at is None and float(info.get("success", 0.0)) >= 1.0:
                solved_at = step
            frames.append(_caption(_frame(env), task, step, solved_at))
            if terminated or truncated:
                break
    finally:
        env.close()
    return frames, solved_at is not None


def check_size(size: int) -> int:
    """``size`` if the offscreen buffer can hold square frames of it."""
    if not 64 <= size <= MAX_SIZE:
        raise PacoError(f"--video-size must be between 64 and {MAX_SIZE} pixels, got {size}")
    return size


def select_tasks(ck: Checkpoint, names: str | None) -> list[str]:
    """The checkpoint's tasks named in ``names`` (comma-separated, ``-v3`` optional), or all."""
    if not names:
        return list(ck.tasks)
    by_short = {short_name(t): t for t in ck.tasks}
    chosen = []
    for name in (n.strip() for n in names.split(",") if n.strip()):
        task = name if name in ck.tasks else by_short.get(short_name(name))
        if task is not None and name.endswith("-v2"):
            resolve_task(name)  # the paper's name: the one-line notice of which task it means
        if task is None:
            raise PacoError(f"--video-tasks: {name} is not a task of {ck.path}; it has "
                            f"{', '.join(map(short_name, ck.tasks))}")
        chosen.append(task)
    return chosen


def write(ck: Checkpoint, out: Path, tasks: list[str], fmt: str, size: int, seed: int) -> list[Path]:
    """``video_<checkpoint>_<task>.<fmt>`` in ``out`` for each task; says on stderr which succeeded."""
    os.environ.setdefault("MUJOCO_GL", backend())
    if os.environ["MUJOCO_GL"] in _INSTALL:
        # Imported here, not on the first render: importing it keeps the importing frames
        # alive, and from inside a render they would hold the env's viewer until exit, whose
        # GL context then fails to free itself after mujoco's module is gone (tracebacks).
        importlib.import_module(f"mujoco.{os.environ['MUJOCO_GL']}")
    print(f"note: rendering {len(tasks)} episode(s) of {ck.policy.config.env.episode_length} "
          f"steps with MUJOCO_GL={os.environ['MUJOCO_GL']} (slow without a GPU; "
          "--video-tasks renders fewer)", file=sys.stderr)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for task in tasks:
        frames, succeeded = episode(ck, task, size, seed)
        path = out / f"video_{ck.name}_{short_name(task)}.{fmt}"
        if fmt == "gif":
            imageio.mimwrite(path, frames, format="GIF", duration=1000 / FPS, loop=0)
        else:
            imageio.mimwrite(path, frames, fps=FPS)
        print(f"note: {short_name(task)}: {'success' if succeeded else 'no success'} in the "
              "rendered episode", file=sys.stderr)
        paths.append(path)
    return paths
