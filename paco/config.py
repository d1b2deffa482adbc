"""Typed, frozen run configuration, named presets, and TOML / ``key=value`` overrides.

A run is described by one `TrainConfig` that nests an `EnvConfig`, an `AgentConfig` and a
`LogConfig`. Presets are plain instances; ``--config FILE.toml`` and ``--set env.goals=fixed``
replace fields by their dotted names, with the value parsed to the field's type.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from paco.counts import count
from paco.errors import PacoError

VARIANTS = ("paco", "maskout", "vanilla", "mtsac")
EVAL_SEED = 12345
"""Default reset seed of `paco eval`; `paco extend` scores its success tables with it too, so
``paco eval --checkpoint OUT --episodes E`` reproduces them."""
BEST_EVAL_SEED = EVAL_SEED + 500_000
"""Default seed of the goal draws on which `paco eval` reports a run's best checkpoint (see
`paco.envs.reseed_goal_draws`): other episodes than those it was chosen on."""


@dataclass(frozen=True)
class EnvConfig:
    """Which Meta-World tasks, and how their episodes run."""

    benchmark: str = "mt10"
    """``mt10`` or ``mt50``; ignored when ``tasks`` is given."""
    tasks: tuple[str, ...] = ()
    """Explicit Meta-World task names (``-v2`` names are aliases of ``-v3``)."""
    goals: str = "random"
    """``random``: a new goal of the task's 50 each episode (MT10-rand); ``fixed``: one goal."""
    episode_length: int = 150
    """Steps per episode. The paper used 150; Meta-World 3 defaults to 500."""
    reward_version: str = "v2"
    """Meta-World's ``reward_function_version``."""
    vector_strategy: str = "sync"
    """``sync`` steps the envs in this process; ``async`` in one subprocess per task."""


@dataclass(frozen=True)
class AgentConfig:
    """The multi-task SAC agent and its compositional networks (Tables 7 and 8)."""

    variant: str = "paco"
    """``paco`` (mask and reset), ``maskout`` (mask only), ``vanilla`` (neither), ``mtsac``."""
    num_groups: int = 5
    """K, the number of parameter groups in Φ."""
    hidden: tuple[int, ...] = (400, 400, 400)
    batch_size: int = 1280
    """Total batch; each task gets ``batch_size // num_tasks`` samples."""
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    composition_lr: float = 3e-4
    alpha_lr: float = 3e-4
    init_alpha: float = 1.0
    gamma: float = 0.99
    tau: float = 0.005
    extreme_loss_threshold: float = 3e3
    """ε: a task whose loss exceeds it gets no gradient in that update (A.2.4)."""


@dataclass(frozen=True)
class LogConfig:
    """Training curves: TensorBoard event files in ``RUN/tb/`` and, on request, Weights & Biases.

    What is logged changes no result, so a resumed run may change these settings.
    """

    every: int = 5000
    """Env steps (all tasks) between points of the training curves; evaluations log at
    their own steps."""
    tensorboard: bool = True
    wandb: bool = False
    wandb_project: str = "paco"
    wandb_group: str = ""
    """W&B run group (``paco sweep`` sets it to the sweep's name); empty for none."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run."""

    env: EnvConfig = field(default_factory=EnvConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    total_steps: int = 20_000_000
    """Environment steps summed over all tasks."""
    exploration_steps: int = 1500
    """Random-action steps per task before learning starts."""
    buffer_size: int = 1_000_000
    """Replay capacity summed over all tasks."""
    eval_every: int = 200_000
    """Evaluate (and checkpoint) every this many total env steps."""
    eval_episodes: int = 10
    """Deterministic evaluation episodes per task."""
    seed: int = 0
    device: str = "auto"
    save_buffer: bool = False
    """Store the replay buffer in checkpoints, so a resumed run continues exactly."""
    log: LogConfig = field(default_factory=LogConfig)


MAX_GROUPS = 1024
"""The largest K a config may hold (``paco extend`` keeps grown runs within it too)."""

PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(),
    # Three tasks that multi-task SAC learns within this budget on a 2-core CPU. The paper's
    # transfer base set (reach, door-open, drawer-open) learned only reach in 240k steps there;
    # drawer-close is left out because `paco extend` demonstrates it as the new task.
    "quick": TrainConfig(
        env=EnvConfig(tasks=("reach-v3", "handle-press-v3", "window-close-v3")),
        agent=AgentConfig(num_groups=3, hidden=(128, 128), batch_size=384),
        total_steps=300_000,
        exploration_steps=1500,
        buffer_size=300_000,
        eval_every=30_000,
        eval_episodes=10,
    ),
    "smoke": TrainConfig(
        env=EnvConfig(tasks=("reach-v3", "push-v3"), episode_length=50),
        agent=AgentConfig(num_groups=2, hidden=(32, 32), batch_size=32),
        total_steps=400,
        exploration_steps=50,
        buffer_size=1000,
        eval_every=200,
        eval_episodes=1,
        log=LogConfig(every=50),
    ),
}


def preset(name: str) -> TrainConfig:
    if name not in PRESETS:
        raise PacoError(f"unknown preset {name!r}; choose one of: {', '.join(PRESETS)}")
    return PRESETS[name]


def to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a config (tuples become lists)."""
    return dataclasses.asdict(config)


def from_dict(data: dict[str, Any]) -> TrainConfig:
    """Rebuild a `TrainConfig` from `to_dict` output; unknown keys are an error."""
    return _apply(TrainConfig(), flatten(data))


def apply_overrides(config: TrainConfig, overrides: dict[str, Any]) -> TrainConfig:
    """Replace fields by dotted name, e.g. ``{"agent.num_groups": "3"}``; strings are parsed."""
    return _apply(config, overrides)


def load_toml(path: str | Path) -> dict[str, Any]:
    """Flattened overrides from a TOML file whose tables mirror the config (``[agent]`` ...)."""
    try:
        with open(path, "rb") as f:
            return flatten(tomllib.load(f))
    except FileNotFoundError:
        raise PacoError(f"config file not found: {path}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise PacoError(f"config file {path} is not valid TOML: {e}") from None
    except OSError as e:
        raise PacoError(f"cannot read config file {path}: {e.strerror}") from None


def parse_set(items: list[str]) -> dict[str, str]:
    """``["agent.num_groups=3"]`` -> ``{"agent.num_groups": "3"}``."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise PacoError(f"--set expects key=value, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def field_docs() -> list[tuple[str, str, str]]:
    """(dotted name, type, default) for every config field, for ``--help``."""
    rows = []
    for prefix, cls, default in (
        ("", TrainConfig, TrainConfig()),
        ("env.", EnvConfig, EnvConfig()),
        ("agent.", AgentConfig, AgentConfig()),
        ("log.", LogConfig, LogConfig()),
    ):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(hints[f.name]):
                continue
            rows.append((prefix + f.name, _type_name(hints[f.name]), repr(getattr(default, f.name))))
    return rows


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp)).replace("typing.", "")


def flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts to dotted keys: ``{"agent": {"tau": 1}}`` -> ``{"agent.tau": 1}``."""
    flat = {}
    for key, value in data.items():
        if isinstance(value, dict):
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[prefix + key] = value
    return flat


def _apply(config: Any, overrides: dict[str, Any], prefix: str = "") -> Any:
    nested: dict[str, dict[str, Any]] = {}
    changes: dict[str, Any] = {}
    hints = typing.get_type_hints(type(config))
    names = {f.name for f in dataclasses.fields(config)}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        full = prefix + key
        if head not in names:
            raise PacoError(f"unknown config key {full!r}; see `paco train --help` for the list")
        if rest:
            if not dataclasses.is_dataclass(hints[head]):
                raise PacoError(f"unknown config key {full!r}")
            nested.setdefault(head, {})[rest] = value
        else:
            if dataclasses.is_dataclass(hints[head]):
                raise PacoError(f"config key {full!r} is a section; set one of its fields")
            changes[head] = _coerce(full, value, hints[head])
    for head, sub in nested.items():
        changes[head] = _apply(getattr(config, head), sub, f"{prefix}{head}.")
    return replace(config, **changes)


def _coerce(key: str, value: Any, tp: Any) -> Any:
    """Parse ``value`` (a string from the command line, or a TOML value) to type ``tp``."""
    try:
        if typing.get_origin(tp) is tuple:
            (item_tp, _) = typing.get_args(tp)
            if isinstance(value, str):
                value = [v for v in value.replace("[", "").replace("]", "").split(",") if v.strip()]
            return tuple(_coerce(key, v, item_tp) for v in value)
        if tp is bool:
            if isinstance(value, bool):
                return value
            if str(value).lower() in ("1", "true", "yes", "on"):
                return True
            if str(value).lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if tp is int:
            return count(value)
        if tp is float:
            return float(value)
        return str(value).strip()
    except (TypeError, ValueError):
        raise PacoError(f"bad value for {key}: {value!r} is not of type {_type_name(tp)}") from None


def validate(config: TrainConfig) -> TrainConfig:
    """Reject values that cannot work, with one line naming the field."""
    a, e = config.agent, config.env
    checks = [
        (a.variant in VARIANTS, f"agent.variant must be one of {', '.join(VARIANTS)}"),
        (e.goals in ("random", "fixed"), "env.goals must be random or fixed"),
        (e.benchmark in ("mt10", "mt50"), "env.benchmark must be mt10 or mt50"),
        (e.reward_version in ("v1", "v2"), "env.reward_version must be v1 or v2"),
        (e.vector_strategy in ("sync", "async"), "env.vector_strategy must be sync or async"),
        (1 <= e.episode_length <= 100_000, "env.episode_length must be in [1, 100000]"),
        (1 <= a.num_groups <= MAX_GROUPS, f"agent.num_groups (K) must be in [1, {MAX_GROUPS}]"),
        (len(a.hidden) >= 1 and all(1 <= h <= 65536 for h in a.hidden),
         "agent.hidden must be one or more sizes in [1, 65536]"),
        (a.batch_size >= 1, "agent.batch_size must be >= 1"),
        (all(x > 0 for x in (a.actor_lr, a.critic_lr, a.composition_lr, a.alpha_lr)),
         "learning rates must be > 0"),
        (a.init_alpha > 0, "agent.init_alpha must be > 0"),
        (0 <= a.gamma <= 1, "agent.gamma must be in [0, 1]"),
        (0 < a.tau <= 1, "agent.tau must be in (0, 1]"),
        (a.extreme_loss_threshold > 0, "agent.extreme_loss_threshold must be > 0"),
        (1 <= config.total_steps <= 10**12, "total_steps (--steps) must be in [1, 1e12]"),
        (config.exploration_steps >= 0, "exploration_steps must be >= 0"),
        (1 <= config.buffer_size <= 10**10, "buffer_size must be in [1, 1e10]"),
        (config.exploration_steps <= 10**12, "exploration_steps must be <= 1e12"),
        (1 <= config.eval_every <= 10**12, "eval_every (--eval-every) must be in [1, 1e12]"),
        (1 <= config.eval_episodes <= 10**6, "eval_episodes (--eval-episodes) must be in [1, 1e6]"),
        (0 <= config.seed < 2**32, "seed must be in [0, 2**32)"),
        (1 <= config.log.every <= 10**12, "log.every (--log-every) must be in [1, 1e12]"),
        (config.device in ("auto", "cpu", "cuda") or config.device.startswith("cuda:"),
         "device must be auto, cpu or cuda"),
    ]
    for ok, message in checks:
        if not ok:
            raise PacoError(message)
    return config
