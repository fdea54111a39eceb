"""Checking values a user gives (flags, config values, API arguments): one place, one wording.

Each returns the value or raises UserError whose message names the flag or argument, so the
CLI prints it as its one line and exits 2. `parse_value` reads a flag's text the way
`config.yaml` would hold it; `coerce` checks a value against a config field's type hint.
"""

from __future__ import annotations

import math
import types
import typing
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


def parse_value(text: str) -> Any:
    """A flag or `--env-kwargs` value: None/null, a number, a list (`0.5,1.2`), or a string."""
    import yaml

    if text.strip().lower() in ("none", "null", "~"):
        return None
    if "," in text:
        return [parse_value(part) for part in text.split(",")]
    for kind in (int, float):  # YAML 1.1 reads "3e-4" as a string; Python does not
        try:
            return kind(text)
        except ValueError:
            pass
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    return value if isinstance(value, int | float | bool | list) else text


def parse_env_kwargs(items: list[str]) -> dict[str, Any]:
    """`--env-kwargs key:value ...` as a mapping of parsed values."""
    out = {}
    for item in items:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise UserError(f"--env-kwargs expects key:value, got {item!r}")
        out[key] = parse_value(value)
    return out


def coerce(name: str, hint: Any, value: Any, source: str) -> Any:
    """Check (and gently convert) one config value against its type hint; `source` (a file,
    "flags") starts the UserError's message. An unsupported hint is a TypeError (a bug)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        for option in options[:-1]:  # e.g. int | str: the first type that fits
            try:
                return coerce(name, option, value, source)
            except UserError:
                pass
        return coerce(name, options[-1], value, source)
    bad = UserError(f"{source}: {name} must be {describe(hint)}, got {value!r}")
    if hint in (int, float) and isinstance(value, str):
        value = parse_value(value)  # YAML 1.1 leaves "3e-4" a string
    if hint is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    if hint is int:  # (inf and NaN are no integer: int() of them would raise)
        if (isinstance(value, bool) or not isinstance(value, int | float)
                or (isinstance(value, float) and not math.isfinite(value))
                or value != int(value)):
            raise bad
        return int(value)
    if hint is float:  # finite: an inf or NaN step size or temperature only diverges
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad
        try:
            result = float(value)  # an int too large for a float: OverflowError
        except OverflowError:
            raise bad from None
        if not math.isfinite(result):
            raise bad
        return result
    if hint is str:
        if not isinstance(value, str):
            raise bad
        return value
    if origin is tuple:
        items = value if isinstance(value, list | tuple) else [value]
        if args[-1] is not Ellipsis and len(items) != len(args):
            raise bad
        return tuple(coerce(name, args[0], v, source) for v in items)
    if origin is dict:
        if not isinstance(value, dict):
            raise bad
        return dict(value)
    raise TypeError(f"config field {name} has unsupported type {hint}")


def describe(hint: Any) -> str:
    """A type hint in words ("an integer", "a comma-separated list of numbers")."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        plural = {int: "integers", float: "numbers", str: "strings"}.get(args[0], str(args[0]))
        return f"a comma-separated list of {plural}"
    return {int: "an integer", float: "a finite number", str: "a string", bool: "true or false",
            dict: "a mapping"}.get(hint, str(hint))
