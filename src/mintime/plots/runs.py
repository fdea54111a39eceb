"""Run directories and their groups: finding the runs under the paths given, and grouping them
by a config field (`--group`), the runs of one group being its seeds."""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from mintime.errors import UserError


def find_runs(dirs: Iterable[str | Path]) -> list[Path]:
    """The run directories (those holding `config.yaml`) in or under each of `dirs`.

    A run directory is returned as it is and not searched further; any other directory is
    searched at any depth (a sweep's `runs/NAME/`, a folder of sweeps). In argument order,
    sorted by path within one argument, each run once. Raises UserError for a path that is
    not a directory, or when no run directory is found at all.
    """
    dirs = [Path(d) for d in dirs]
    found: list[Path] = []
    seen: set[Path] = set()
    for top in dirs:
        if not top.is_dir():
            raise UserError(f"{top} is not a directory")
        runs = []
        for here, subdirs, files in os.walk(top):
            if "config.yaml" in files:
                runs.append(Path(here))
                subdirs.clear()  # a run's own folders (hits/, snapshots/) hold no runs
            else:
                subdirs[:] = sorted(d for d in subdirs if not d.startswith("."))
        for run in sorted(runs):
            if run.resolve() not in seen:
                seen.add(run.resolve())
                found.append(run)
    if not found:
        shown = ", ".join(str(d) for d in dirs) or "(none given)"
        raise UserError(f"no run directories (with config.yaml) found in {shown}")
    return found


def group_field(name: str) -> str:
    """The config field `--group` names (dashes allowed); UserError for an unknown one."""
    from mintime.config import TrainConfig

    field = name.replace("-", "_")
    known = list(TrainConfig.keys())
    if field not in known:
        raise UserError(f"unknown --group {name!r}: not a config field (e.g. formulation, "
                        f"time_limit, env, reset_penalty, seed)")
    return field


def group_label(config: Any, field: str) -> str:
    """A run's group under config `field`, as text.

    A field that only applies to some formulations (`time_limit`, `reset_penalty` for
    min-time; `episode_length` for guiding and contact) is labelled with the formulation's
    name in the runs it does not apply to: grouping by time limit gives "100", "1000",
    "guiding", ...
    """
    from mintime.config import FORMULATION_FIELDS

    limited = {f for fields in FORMULATION_FIELDS.values() for f in fields}
    if field in limited and field not in FORMULATION_FIELDS.get(config.formulation, ()):
        return str(config.formulation)
    return _text(getattr(config, field))


def group_runs(run_dirs: Sequence[Path], group: str) -> dict[str, list[Path]]:
    """Runs by their `group` label (see `group_label`), groups in `_group_order`."""
    from mintime.config import load_config

    field = group_field(group)
    groups: dict[str, list[Path]] = {}
    for run in run_dirs:
        config = load_config(Path(run) / "config.yaml")
        groups.setdefault(group_label(config, field), []).append(Path(run))
    return {label: groups[label] for label in sorted(groups, key=_group_order)}


def run_envs(runs: Sequence[Path]) -> str:
    """The envs of `runs` (their config.yaml), sorted, as one text for a title."""
    from mintime.config import load_config

    return ", ".join(sorted({load_config(run / "config.yaml").env for run in runs}))


def _text(value: Any) -> str:
    if isinstance(value, list | tuple):
        return ",".join(_text(v) for v in value)
    if isinstance(value, dict):
        return " ".join(f"{k}:{_text(v)}" for k, v in sorted(value.items())) or "{}"
    return str(value)


def _group_order(label: str) -> tuple[int, float, str]:
    """Numbers first, in numeric order (time limits), then text in alphabetical order."""
    try:
        return 0, float(label), label
    except ValueError:
        return 1, 0.0, label
