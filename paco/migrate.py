"""Old configs read as the runs that saved them were made: one migration per format version.

Every config a run writes (its ``config.json`` and each checkpoint's ``config``) carries
``format``, `CONFIG_FORMAT` at the time. `paco.config.from_dict` passes what it reads through
`migrate` first, which applies each step from the config's format up to the current one, so
``paco train --resume``, ``paco eval``, ``paco extend``, ``paco analyze`` and ``paco.load``
see an old run with the settings it was made with, not today's defaults.
"""

from __future__ import annotations

from typing import Any

from paco.errors import PacoError

CONFIG_FORMAT = 2
"""The format of configs this paco writes. 1: configs without a ``format`` key (written
before configs carried one); 2: the same keys, with ``format``."""

FORMAT_1_MISSING: dict[str, Any] = {
    "buffer_per_task": 0,
    "warmup_actions": "uniform",
    "agent.alpha_lr": 3e-4,
    "agent.log_alpha_min": None,
    "agent.log_alpha_max": None,
    "agent.target_entropy": -4.0,
    "agent.extreme_test": "split",
    "agent.std_transform": "tanh",
    "agent.init": "torch",
    "agent.composition_init": "row_sum_one",
    "agent.composition_critic_weight": 1.0,
}
"""What a format-1 config that lacks one of these keys meant by it: the setting paco had
before the key existed (the keys came with the official code's values as defaults)."""


def _from_format_1(flat: dict[str, Any]) -> dict[str, Any]:
    return FORMAT_1_MISSING | flat


_STEPS = {1: _from_format_1}
"""The migration from each format to the next, by the format it starts from."""


def migrate(flat: dict[str, Any]) -> dict[str, Any]:
    """A saved config's values by dotted key, of any format, as the current format's (without
    the ``format`` key). A format newer than this paco's is refused in one line."""
    flat = dict(flat)
    version = flat.pop("format", 1)
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= CONFIG_FORMAT:
        raise PacoError(f"this config has format {version!r}, and this paco reads formats 1 to "
                        f"{CONFIG_FORMAT}; upgrade paco to read it")
    for step in range(version, CONFIG_FORMAT):
        flat = _STEPS[step](flat)
    return flat
