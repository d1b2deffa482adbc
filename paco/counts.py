"""Whole numbers from the command line, e-notation included: ``--steps 2e7`` is 20000000.

Every count option of every ``paco`` command (and ``--set`` for integer config keys) parses
with `count`, so ``1e3`` means 1000 everywhere and ``1.5e0`` is refused everywhere. Cheap to
import: the parsers use it before any heavy module loads.
"""

from __future__ import annotations

import argparse
from decimal import Decimal, InvalidOperation

_MAX_DIGITS = 100
"""Longer numbers are refused before `int` would spend time and memory building them (1e999999999)."""


class NotACount(ValueError, argparse.ArgumentTypeError):
    """A value that is not a whole number: argparse prints its message as it is, and code
    that parses config values catches it as the ValueError it also is."""


def count(value: str | int | float) -> int:
    """``value`` as an exact int: ``"1000"``, ``"1e3"`` and ``1000.0`` are 1000.

    Parsed as a `Decimal`, so large values such as ``1e12`` stay exact; fractions (``1.5e0``,
    ``1e-3``), ``nan`` and ``inf`` raise `NotACount`. Signs pass through, so range checks
    can name the option's limits.
    """
    if isinstance(value, int):
        return int(value)
    try:
        number = Decimal(str(value).strip())
    except InvalidOperation:
        number = Decimal("NaN")
    if not number.is_finite() or number != number.to_integral_value():
        raise NotACount(f"expects a whole number such as 1000 or 2e7, got {value!r}")
    if number.adjusted() >= _MAX_DIGITS:
        raise NotACount(f"{value!r} is too large")
    return int(number)
