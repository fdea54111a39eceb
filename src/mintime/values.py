"""Checking numbers a user gives (flags, config values, API arguments): one place, one wording.

Each returns the value or raises UserError (a ValueError) whose message names the flag or
argument, so the CLI prints it as its one line and exits 2.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mintime.errors import UserError


def integer(name: str, value: Any, minimum: int | None = None) -> int:
    """`value` (an int or an integral float; not a bool, not text) as an int of at least
    `minimum`."""
    if (isinstance(value, bool) or not isinstance(value, int | np.integer | float)
            or not math.isfinite(value) or value != int(value)
            or (minimum is not None and value < minimum)):
        raise _not_integer(name, value, minimum)
    return int(value)


def parse_integer(flag: str, text: str, minimum: int | None = None) -> int:
    """A flag's text ("20000", "2e4") as an int of at least `minimum`."""
    try:
        value = float(text.strip())
    except ValueError:
        raise _not_integer(flag, text, minimum) from None
    if not math.isfinite(value) or value != int(value) or (minimum is not None
                                                             and value < minimum):
        raise _not_integer(flag, text, minimum)
    return int(value)


def _not_integer(name: str, value: Any, minimum: int | None) -> UserError:
    kind = {None: "an", 0: "a non-negative", 1: "a positive"}.get(minimum, f">= {minimum}: an")
    return UserError(f"{name} must be {kind} integer, got {value!r}")


def number(name: str, value: Any, positive: bool = True) -> float:
    """`value` (a number or a flag's text) as a finite float, positive unless
    `positive=False`."""
    bad = UserError(f"{name} must be a {'positive ' if positive else ''}number, got {value!r}")
    try:
        result = float(value.strip() if isinstance(value, str) else value)
    except (TypeError, ValueError):
        raise bad from None
    if isinstance(value, bool) or not math.isfinite(result) or (positive and result <= 0):
        raise bad
    return result
