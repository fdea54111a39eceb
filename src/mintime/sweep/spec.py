"""A sweep's grid spec: a base config and a grid of config fields, expanded into named runs.

A sweep file holds a base config (any `TrainConfig` fields) and a grid (field -> list of values);
every combination of grid values, in grid order, is one run::

    base: {env: reacher-easy, steps: 100000, time_limit: 1000}
    grid: {formulation: [min-time, guiding, contact], seed: [0, 1, 2]}

A grid value that does not apply to a run's formulation (a time limit for a guiding run, see
`config.FORMULATION_FIELDS`) is ignored for that run: it is left out of the run's config and its
name, so two cells that differ only in it are one run, trained once.

Run names are the applicable grid values as `field=value` joined by commas, in grid order
(`formulation=min-time,seed=0`); characters other than letters, digits and `._+-` become `_`,
lists are joined with `-` (`hidden=64-64`). A grid with no applicable fields names its one run
`base`.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from mintime.errors import UserError
from mintime.files import read_yaml

if TYPE_CHECKING:
    from mintime.config import TrainConfig

_NAME_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]")
_MAX_NAME = 200


@dataclass(frozen=True)
class SweepSpec:
    """A sweep: `base` config fields and a `grid` of field -> values (plain YAML data)."""

    base: dict[str, Any]
    grid: dict[str, list[Any]]
    #: Where it came from, for messages: the file's path, or "sweep" for one built in code.
    source: str = "sweep"

    def to_yaml(self) -> str:
        return yaml.safe_dump({"base": self.base, "grid": self.grid}, sort_keys=False)


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: its name (its directory under runs/) and its full config."""

    name: str
    config: TrainConfig
    #: The grid values that make this run (those that apply to its formulation), by field.
    values: dict[str, Any] = field(default_factory=dict)


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and check a sweep file (UserError, one line, for anything wrong with it)."""
    data = read_yaml(path, "sweep file")
    return as_spec(data, source=str(path))


def as_spec(spec: SweepSpec | Mapping[str, Any], source: str = "sweep") -> SweepSpec:
    """A SweepSpec from a spec or a plain {"base": {...}, "grid": {...}} mapping, checked:
    known fields only, grid values non-empty lists, and every run's config valid."""
    if isinstance(spec, SweepSpec):
        data: Any = {"base": spec.base, "grid": spec.grid}
        source = spec.source
    else:
        data = spec
    from mintime.config import RECORD_FIELDS, TrainConfig

    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise UserError(f"{source}: expected a mapping with base and grid")
    extra = sorted(set(data) - {"base", "grid"}, key=str)
    if extra:
        raise UserError(f"{source}: unknown key(s) {', '.join(map(str, extra))} "
                        f"(a sweep has base and grid)")
    known = set(TrainConfig.keys()) - set(RECORD_FIELDS)
    parts = {}
    for part in ("base", "grid"):
        value = data.get(part) or {}
        if not isinstance(value, Mapping):
            raise UserError(f"{source}: {part} must be a mapping of config fields, "
                            f"got {value!r}")
        unknown = sorted(set(value) - known, key=str)
        if unknown:
            raise UserError(f"{source}: unknown config field(s) in {part}: "
                            f"{', '.join(map(str, unknown))}")
        parts[part] = {str(k): _plain(v) for k, v in value.items()}
    for name, values in parts["grid"].items():
        if not isinstance(values, list) or not values:
            raise UserError(f"{source}: grid.{name} must be a non-empty list of values, "
                            f"got {values!r}")
    checked = SweepSpec(base=parts["base"], grid=parts["grid"], source=source)
    expand(checked)  # every run's config is valid and the names are unique
    return checked


def expand(spec: SweepSpec | Mapping[str, Any]) -> list[SweepRun]:
    """The sweep's runs in grid order (the last grid field varies fastest), de-duplicated:
    a grid value that does not apply to the run's formulation is dropped from that run."""
    if not isinstance(spec, SweepSpec):
        spec = as_spec(spec)
    from mintime.config import FORMULATION_FIELDS, TrainConfig, dump_config

    optional = set().union(*FORMULATION_FIELDS.values())
    default_formulation = TrainConfig().formulation
    runs: list[SweepRun] = []
    by_name: dict[str, str] = {}  # name -> the config it stands for (as YAML)
    for cell in itertools.product(*spec.grid.values()):
        values = dict(zip(spec.grid, cell, strict=True))
        formulation = values.get("formulation", spec.base.get("formulation",
                                                              default_formulation))
        own = FORMULATION_FIELDS.get(formulation, ())
        values = {k: v for k, v in values.items() if k not in optional or k in own}
        # The name is built from the checked values (0.0003 and "3e-4" are one value).
        config = _config(spec, values)
        name = ",".join(f"{k}={name_value(getattr(config, k))}" for k in values) or "base"
        if len(name) > _MAX_NAME:
            raise UserError(f"{spec.source}: run name too long ({len(name)} characters): "
                            f"use fewer or shorter grid values")
        text = dump_config(config)
        if name in by_name:
            if by_name[name] != text:
                raise UserError(f"{spec.source}: two different runs would both be named "
                                f"{name}; make their grid values differ in letters or digits")
            continue  # the same run again (a value ignored by its formulation)
        by_name[name] = text
        runs.append(SweepRun(name=name, config=config,
                             values={k: getattr(config, k) for k in values}))
    return runs


def _config(spec: SweepSpec, values: dict[str, Any]) -> TrainConfig:
    from mintime.config import TrainConfig

    where = spec.source if not values else \
        f"{spec.source} ({', '.join(f'{k}={v}' for k, v in values.items())})"
    try:
        return TrainConfig.from_dict({**spec.base, **values}, source=where)
    except UserError as error:  # TrainConfig's own checks do not name the source
        message = str(error)
        raise UserError(message if message.startswith(where) else f"{where}: {message}") \
            from None


def _plain(value: Any) -> Any:
    """YAML-safe data: tuples become lists (a spec built in code may hold them)."""
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


def name_value(value: Any) -> str:
    """A grid value as it appears in a run's name."""
    if isinstance(value, bool) or value is None:
        return str(value).lower()
    if isinstance(value, list | tuple):
        return "-".join(name_value(v) for v in value)
    if isinstance(value, Mapping):
        return "_".join(f"{k}-{name_value(v)}" for k, v in value.items())
    return _NAME_UNSAFE.sub("_", str(value)) or "_"
