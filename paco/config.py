"""Typed, frozen run configuration, named presets, and TOML / ``key=value`` overrides.

A run is described by one `TrainConfig` that nests an `EnvConfig`, an `AgentConfig` and a
`LogConfig`. Presets are plain instances; ``--config FILE.toml`` and ``--set env.goals=fixed``
replace fields by their dotted names, with the value parsed to the field's type.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import tomllib
import types
import typing
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from paco.counts import count
from paco.errors import PacoError
from paco.helptext import attribute_docs
from paco.migrate import CONFIG_FORMAT, migrate

EXTREME_LOSSES = ("mask_reset", "mask", "off")
VARIANTS: dict[str, dict[str, str]] = {
    "paco": {"network": "compositional", "extreme_loss": "mask_reset"},
    "maskout": {"network": "compositional", "extreme_loss": "mask"},
    "vanilla": {"network": "compositional", "extreme_loss": "off"},
    "mtsac": {"network": "onehot", "extreme_loss": "off"},
}
"""The paper's methods as `AgentConfig` settings: ``--variant NAME`` (and the ``agent.variant``
key of runs made before ``agent.network`` and ``agent.extreme_loss`` existed) stands for them."""
STD_TRANSFORMS = ("clipped_exp", "tanh")
INITS = ("official", "torch")
COMPOSITION_INITS = ("normal", "row_sum_one")
EXTREME_TESTS = ("total", "split")
WARMUP_ACTIONS = ("policy", "uniform")
EVAL_SEED = 12345
"""Default seed of `paco eval`'s episode plan (`paco.evaluate.plan_episodes`); `paco extend`
scores its success tables with it too, so ``paco eval --checkpoint OUT --episodes E``
reproduces them."""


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
    drawer_open_weights: tuple[float, ...] = (1.0, 1.0)
    """Weights of drawer-open's two v2 reward terms, caging and opening: its reward becomes
    5 (a caging + b opening). (1, 1) is Meta-World's reward; a smaller caging weight lowers the
    plateau of a hand held at the handle (Meta-World issue #480; PR #264 suggests 0.4, 1.6).
    Other tasks are unchanged."""
    vector_strategy: str = "sync"
    """``sync`` steps the envs in this process; ``async`` in one subprocess per task;
    ``worker`` all the training envs in one child process (`paco.env_worker`), which with
    ``overlap_collection`` step on a second core while this process updates. Without overlap
    all three give the same numbers."""


@dataclass(frozen=True)
class AgentConfig:
    """The multi-task SAC agent and its compositional networks (Tables 7 and 8)."""

    network: str = "compositional"
    """``compositional``: every layer is θ_τ = Φ w_τ with a learned W (PaCo); ``onehot``: one
    plain MLP with the task's one-hot code in its input (Multi-Task SAC), K unused."""
    extreme_loss: str = "mask_reset"
    """What happens to a task whose loss is extreme (A.2.4): ``mask_reset`` masks it out of the
    update and resets its w from the healthy tasks'; ``mask`` only masks; ``off`` neither."""
    num_groups: int = 5
    """K, the number of parameter groups in Φ."""
    hidden: tuple[int, ...] = (400, 400, 400)
    batch_size: int = 1280
    """Total batch; each task gets ``batch_size // num_tasks`` samples."""
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    composition_lr: float = 3e-4
    alpha_lr: float = 1e-4
    """The temperatures' learning rate (the official code's ``alpha_lr``)."""
    log_alpha_min: float | None = -10.0
    """Floor of log α where the losses use it (the official ``min_log_alpha``): a log α below
    it counts as the floor and gets no gradient. None: no floor."""
    log_alpha_max: float | None = 0.0
    """Ceiling of log α, clamped in place after every update (``max_log_alpha``). None: none."""
    init_alpha: float = 1.0
    target_entropy: float | str = "auto"
    """``auto``: ALF's default, Σ over action dims of log(high - low) + log 0.1, which is
    4 (log 2 + log 0.1) = -6.44 for Meta-World's [-1, 1]^4; or a number (-4 is -|A|)."""
    gamma: float = 0.99
    tau: float = 0.005
    extreme_loss_threshold: float = 3e3
    """ε: a task whose loss exceeds it gets no gradient in that update (A.2.4)."""
    composition_critic_weight: float = 0.5
    """The critic loss's weight in W's gradient, which is this times the critic's plus the
    actor's. 0.5 is the official code's: ALF's TD loss is zero on the second step of its
    two-step batches and is averaged over both. For every other parameter this is only a
    rescale, which Adam ignores; W is the one learned from both losses."""
    extreme_test: str = "total"
    """Which loss is tested against ε. ``total``: each task's critic, actor and α losses
    together, as the official code sums them, then all of that task's terms are masked;
    ``split``: the critic loss and then the actor loss, masked separately."""
    std_transform: str = "clipped_exp"
    """The actor's std from its raw output: ``clipped_exp`` exp(clamp(raw, -10, 2)), as the
    official code; ``tanh`` log-std squashed smoothly into [-5, 2]."""
    init: str = "official"
    """``official``: zero biases, Xavier-uniform actor hidden layers, U(±1/√fan_in) critic
    hidden layers, U(±0.003) critic output, truncated-normal gain-0.3 actor output;
    ``torch``: nn.Linear's default everywhere. Either way the K groups start identical."""
    composition_init: str = "normal"
    """W's initial rows: ``normal`` every entry N(0, 1), as the official code;
    ``row_sum_one`` the same draw re-centred so that each row sums to 1."""


@dataclass(frozen=True)
class LogConfig:
    """Training curves: TensorBoard event files in ``RUN/tb/`` and, on request, Weights & Biases.

    What is logged changes no result, so a resumed run may change these settings.
    """

    every: int = 5000
    """Env steps (all tasks) between points of the training curves; evaluations log at
    their own steps."""
    tensorboard: bool = True
    """Write TensorBoard event files in ``RUN/tb/`` (``--no-tensorboard``: none)."""
    wandb: bool = False
    """Log the same curves to Weights & Biases (``--wandb``; needs the ``wandb`` extra)."""
    wandb_project: str = "paco"
    """W&B project the run goes to."""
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
    """Steps per task before learning starts (their actions: ``warmup_actions``)."""
    warmup_actions: str = "policy"
    """Actions of the exploration steps: ``policy`` the untrained agent's stochastic policy,
    as the official code collects them; ``uniform`` uniform random actions."""
    buffer_size: int = 1_000_000
    """Replay capacity summed over all tasks; used only when ``buffer_per_task`` is 0."""
    buffer_per_task: int = 1_000_000
    """Replay capacity of each task (the official code keeps 1M per env, with as many envs as
    tasks); 0: ``buffer_size // tasks``, how runs made before this key were sized."""
    eval_every: int = 200_000
    """Evaluate (and checkpoint) every this many total env steps."""
    eval_episodes: int = 10
    """Deterministic evaluation episodes per task."""
    eval_init_noise: float = 0.0
    """Offset (m, uniform per axis, at most this) of the hand's start in each evaluation
    episode, so that a deterministic policy on a fixed goal runs distinct episodes; 0 (the
    paper's evaluation) starts every episode from the task's own hand position."""
    seed: int = 0
    device: str = "auto"
    save_buffer: bool = False
    """Store the replay buffer in checkpoints, so a resumed run continues exactly."""
    overlap_collection: bool = False
    """Step the envs (in a worker thread, the async envs' processes or the ``worker`` child)
    while the agent updates, so that a second core hides the env step (on in ``quick``). This
    changes the algorithm a little: the update beside vector step t draws from the steps
    before t only, so the actor acting at step t+1 is one update behind the data (without
    overlap, the update after step t draws from step t too). As many updates as without
    overlap (one fewer where learning starts at step 0). Off: the paper's order, collect then
    update."""
    log: LogConfig = field(default_factory=LogConfig)


MAX_INIT_NOISE = 0.05
"""The largest offset of the hand's start an evaluation may draw (5 cm): more would change
the task, not vary its episodes."""
MAX_GROUPS = 1024
"""The largest K a config may hold (``paco extend`` keeps grown runs within it too)."""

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
    """Parse ``value`` (a string from the command line, or a TOML value) to type ``tp``.

    A union tries its types in order; ``none`` (or None) is None where the union has it.
    """
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        members = typing.get_args(tp)
        if type(None) in members and (value is None or str(value).strip().lower() == "none"):
            return None
        for member in (m for m in members if m is not type(None)):
            with contextlib.suppress(PacoError):
                return _coerce(key, value, member)
        raise PacoError(f"bad value for {key}: {value!r} is not of type {_type_name(tp)}")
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


def variant_name(agent: AgentConfig) -> str:
    """The `VARIANTS` shorthand of an agent's network and extreme-loss settings, e.g.
    ``paco``; a pair with no shorthand is named ``NETWORK+EXTREME_LOSS``."""
    pair = {"network": agent.network, "extreme_loss": agent.extreme_loss}
    return next((name for name, keys in VARIANTS.items() if keys == pair),
                f"{agent.network}+{agent.extreme_loss}")


def _expand_variant(flat: dict[str, Any]) -> dict[str, Any]:
    """Dotted overrides with an ``agent.variant`` replaced by the two keys it stands for."""
    if "agent.variant" not in flat:
        return flat
    flat = dict(flat)
    name = str(flat.pop("agent.variant")).strip()
    if name not in VARIANTS:
        raise PacoError(f"unknown variant {name!r}; choose one of: {', '.join(VARIANTS)}")
    return {f"agent.{key}": value for key, value in VARIANTS[name].items()} | flat


CPU_AGENT = {"alpha_lr": 3e-4, "log_alpha_min": None, "log_alpha_max": None,
             "target_entropy": -4.0, "extreme_test": "split", "std_transform": "tanh",
             "init": "torch", "composition_init": "row_sum_one", "composition_critic_weight": 1.0}
"""The agent settings of the small CPU presets where they differ from the official code's (its
values are the defaults): a smooth std, nn.Linear's initialisation, W rows summing to one, the
critic and actor weighing equally in W's gradient, the critic and actor losses tested against
ε apart, no clamp on log α, α learning as fast as the networks, and -|A| as target entropy."""

PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(),
    # Three tasks that multi-task SAC learns within this budget on a 2-core CPU. The paper's
    # transfer base set (reach, door-open, drawer-open) learned only reach in 240k steps there;
    # drawer-close is left out because `paco extend` demonstrates it as the new task.
    "quick": TrainConfig(
        # the envs step in a child process beside each update: both cores of a laptop work
        # (docs/cpu-speed.md); it learned as in turn over seeds 0-2 (docs/presets.md)
        env=EnvConfig(tasks=("reach-v3", "handle-press-v3", "window-close-v3"),
                      vector_strategy="worker"),
        agent=AgentConfig(num_groups=3, hidden=(128, 128), batch_size=384, **CPU_AGENT),
        total_steps=300_000,
        exploration_steps=1500,
        warmup_actions="uniform",
        buffer_size=300_000,
        buffer_per_task=0,
        eval_every=30_000,
        eval_episodes=10,
        overlap_collection=True,
    ),
    # The smallest real run, for tests and trying the wiring: seconds on a CPU.
    "smoke": TrainConfig(
        env=EnvConfig(tasks=("reach-v3", "push-v3"), episode_length=50),
        agent=AgentConfig(num_groups=2, hidden=(32, 32), batch_size=32, **CPU_AGENT),
        total_steps=400,
        exploration_steps=50,
        warmup_actions="uniform",
        buffer_size=1000,
        buffer_per_task=0,
        eval_every=200,
        eval_episodes=1,
        log=LogConfig(every=50),
    ),
}
OFFICIAL: dict[str, Any] = {
    k: v for k, v in flatten(dataclasses.asdict(TrainConfig())).items()
    if k in {"buffer_per_task", "warmup_actions"} | {f"agent.{key}" for key in CPU_AGENT}}
"""The official code's value of every setting where the small CPU presets differ from it:
the defaults, which the paper preset has."""
PRESETS["quick-official"] = _apply(PRESETS["quick"], OFFICIAL)
# The paper's transfer base set (A.3.1), with the official settings, for
# `paco extend --new-task drawer-close-v2`. Fixed goals (MT10-fixed, the setting of the
# paper's W figures): with random goals this set learned only reach in 240k steps here.
PRESETS["transfer"] = TrainConfig(
    env=EnvConfig(tasks=("reach-v3", "door-open-v3", "drawer-open-v3"), goals="fixed"),
    agent=AgentConfig(num_groups=3, hidden=(128, 128), batch_size=384),
    total_steps=1_800_000,
    exploration_steps=1500,
    buffer_per_task=600_000,
    eval_every=60_000,
    eval_episodes=10,
)


def preset(name: str) -> TrainConfig:
    if name not in PRESETS:
        raise PacoError(f"unknown preset {name!r}; choose one of: {', '.join(PRESETS)}")
    return PRESETS[name]


def replay_capacity(config: TrainConfig, num_tasks: int) -> int:
    """Replay transitions kept per task: ``buffer_per_task``, or if 0 ``buffer_size // tasks``."""
    return config.buffer_per_task or max(1, config.buffer_size // num_tasks)


def to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a config (tuples become lists); a whole run's config carries its
    ``format`` (`paco.migrate`)."""
    data = dataclasses.asdict(config)
    return data | {"format": CONFIG_FORMAT} if isinstance(config, TrainConfig) else data


def from_dict(data: dict[str, Any]) -> TrainConfig:
    """Rebuild a `TrainConfig` from `to_dict` output; unknown keys are an error.

    An older format is migrated first (`paco.migrate`: a run's config.json or checkpoint from
    before a key existed loads as the run was made); a key still missing takes its default.
    """
    return _apply(TrainConfig(), _expand_variant(migrate(flatten(data))))


def apply_overrides(config: TrainConfig, overrides: dict[str, Any]) -> TrainConfig:
    """Replace fields by dotted name, e.g. ``{"agent.num_groups": "3"}``; strings are parsed.
    ``agent.variant`` stands for the keys `VARIANTS` gives it."""
    return _apply(config, _expand_variant(overrides))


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


def field_docs() -> list[tuple[str, str, str, str]]:
    """(dotted name, type, default, docstring) for every config field, for ``--help``."""
    rows = []
    for prefix, cls, default in (
        ("", TrainConfig, TrainConfig()),
        ("env.", EnvConfig, EnvConfig()),
        ("agent.", AgentConfig, AgentConfig()),
        ("log.", LogConfig, LogConfig()),
    ):
        hints = typing.get_type_hints(cls)
        docs = attribute_docs(cls)
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(hints[f.name]):
                continue
            rows.append((prefix + f.name, _type_name(hints[f.name]),
                         repr(getattr(default, f.name)), docs.get(f.name, "")))
    return rows


BUILTIN_NETWORKS = ("compositional", "onehot")
"""The networks `paco.nn.NETWORKS` declares itself (tests/test_commands.py compares them)."""


def network_names() -> tuple[str, ...]:
    """The ``agent.network`` names known so far: `paco.nn.NETWORKS`'s once paco.nn is imported
    (code that registers a network has imported it), else `BUILTIN_NETWORKS`, so that checking
    a config does not load torch."""
    networks = getattr(sys.modules.get("paco.nn"), "NETWORKS", None)
    return BUILTIN_NETWORKS if networks is None else tuple(networks)


def validate(config: TrainConfig) -> TrainConfig:
    """Reject values that cannot work, with one line naming the field."""
    checks = [*_method_checks(config.agent), *_env_checks(config.env),
              *_agent_checks(config.agent), *_run_checks(config)]
    for ok, message in checks:
        if not ok:
            raise PacoError(message)
    return config


def _method_checks(a: AgentConfig) -> list[tuple[bool, str]]:
    """(passes, message) for the agent's network and extreme-loss handling."""
    networks = network_names()
    return [
        (a.network in networks, f"agent.network must be one of {', '.join(networks)}"),
        (a.extreme_loss in EXTREME_LOSSES,
         f"agent.extreme_loss must be one of {', '.join(EXTREME_LOSSES)}"),
    ]


def _env_checks(e: EnvConfig) -> list[tuple[bool, str]]:
    """(passes, message) for each ``env.*`` setting."""
    return [
        (e.goals in ("random", "fixed"), "env.goals must be random or fixed"),
        (e.benchmark in ("mt10", "mt50"), "env.benchmark must be mt10 or mt50"),
        (e.reward_version in ("v1", "v2"), "env.reward_version must be v1 or v2"),
        (len(e.drawer_open_weights) == 2 and all(math.isfinite(w) and w >= 0
                                                 for w in e.drawer_open_weights),
         "env.drawer_open_weights must be two numbers >= 0 (caging, opening)"),
        (e.drawer_open_weights == (1.0, 1.0) or e.reward_version == "v2",
         "env.drawer_open_weights needs env.reward_version v2 (its terms are v2's)"),
        (e.vector_strategy in ("sync", "async", "worker"),
         "env.vector_strategy must be sync, async or worker"),
        (1 <= e.episode_length <= 100_000, "env.episode_length must be in [1, 100000]"),
    ]


def _agent_checks(a: AgentConfig) -> list[tuple[bool, str]]:
    """(passes, message) for the agent's sizes, learning rates and loss settings."""
    return [
        (1 <= a.num_groups <= MAX_GROUPS, f"agent.num_groups (K) must be in [1, {MAX_GROUPS}]"),
        (len(a.hidden) >= 1 and all(1 <= h <= 65536 for h in a.hidden),
         "agent.hidden must be one or more sizes in [1, 65536]"),
        (a.batch_size >= 1, "agent.batch_size must be >= 1"),
        (all(x > 0 for x in (a.actor_lr, a.critic_lr, a.composition_lr, a.alpha_lr)),
         "learning rates must be > 0"),
        (a.init_alpha > 0, "agent.init_alpha must be > 0"),
        (all(b is None or not math.isnan(b) for b in (a.log_alpha_min, a.log_alpha_max)),
         "agent.log_alpha_min and agent.log_alpha_max must be numbers or none"),
        (None in (a.log_alpha_min, a.log_alpha_max) or a.log_alpha_min <= a.log_alpha_max,
         "agent.log_alpha_min must be <= agent.log_alpha_max"),
        (a.target_entropy == "auto" or (isinstance(a.target_entropy, int | float)
                                        and math.isfinite(a.target_entropy)),
         "agent.target_entropy must be auto or a finite number"),
        (a.extreme_test in EXTREME_TESTS, f"agent.extreme_test must be {' or '.join(EXTREME_TESTS)}"),
        (a.std_transform in STD_TRANSFORMS,
         f"agent.std_transform must be {' or '.join(STD_TRANSFORMS)}"),
        (a.init in INITS, f"agent.init must be {' or '.join(INITS)}"),
        (a.composition_init in COMPOSITION_INITS,
         f"agent.composition_init must be {' or '.join(COMPOSITION_INITS)}"),
        (0 <= a.gamma <= 1, "agent.gamma must be in [0, 1]"),
        (0 < a.tau <= 1, "agent.tau must be in (0, 1]"),
        (a.extreme_loss_threshold > 0, "agent.extreme_loss_threshold must be > 0"),
        (math.isfinite(a.composition_critic_weight) and a.composition_critic_weight > 0,
         "agent.composition_critic_weight must be a number > 0"),
    ]


def _run_checks(config: TrainConfig) -> list[tuple[bool, str]]:
    """(passes, message) for the run's own settings: steps, replay, evaluation, seed, device."""
    return [
        (1 <= config.total_steps <= 10**12, "total_steps (--steps) must be in [1, 1e12]"),
        (config.exploration_steps >= 0, "exploration_steps must be >= 0"),
        (1 <= config.buffer_size <= 10**10, "buffer_size must be in [1, 1e10]"),
        (0 <= config.buffer_per_task <= 10**10, "buffer_per_task must be in [0, 1e10]"),
        (config.warmup_actions in WARMUP_ACTIONS,
         f"warmup_actions must be {' or '.join(WARMUP_ACTIONS)}"),
        (config.exploration_steps <= 10**12, "exploration_steps must be <= 1e12"),
        (1 <= config.eval_every <= 10**12, "eval_every (--eval-every) must be in [1, 1e12]"),
        (1 <= config.eval_episodes <= 10**6, "eval_episodes (--eval-episodes) must be in [1, 1e6]"),
        (0 <= config.eval_init_noise <= MAX_INIT_NOISE,
         f"eval_init_noise must be in [0, {MAX_INIT_NOISE}] (metres)"),
        (0 <= config.seed < 2**32, "seed must be in [0, 2**32)"),
        (1 <= config.log.every <= 10**12, "log.every (--log-every) must be in [1, 1e12]"),
        (config.device in ("auto", "cpu", "cuda") or config.device.startswith("cuda:"),
         "device must be auto, cpu or cuda"),
    ]
