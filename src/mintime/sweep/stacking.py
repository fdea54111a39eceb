"""`--batched`: which runs of a sweep train together as one stack of seeds, and which alone.

A pure function of the sweep's runs and what their directories hold (`plan_units`), so that the
same sweep file, `--max-stack` and disk state always give the same stacks, and a rerun resumes
a stacked group as the group it was:

- runs that differ only in `seed` form a group (in grid order of their first run); a group's
  new runs, in seed order, are cut into stacks of at most `max_stack` (30 seeds with
  `max_stack` 8: stacks of 8, 8, 8, 6);
- a run directory that holds a `stack.json` (a member of a stacked group that did not finish)
  resumes with its recorded group, whatever `max_stack` is now;
- an interrupted run without `stack.json` (from a sweep run without `--batched`) resumes alone,
  as an ordinary run;
- a run that cannot be stacked (`stack_refusal`: a mode other than sync, a pixel task) trains
  alone, with one warning line per group;
- finished runs are in no unit (skipped).

Without `--batched` every run is its own unit, except a recorded group, which still resumes as
a group: its seeds were trained together up to the group's checkpoint.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from mintime.sweep.spec import SweepRun, name_value

if TYPE_CHECKING:
    from mintime.config import TrainConfig

#: The file a stacked group writes into each of its members (by `training.train_stacked`).
STACK_FILE = "stack.json"


@dataclass(frozen=True)
class OnDisk:
    """What the planner needs of a run's directory: its state ("new", "partial" or "done",
    `worker.run_state`) and, for a member of a stacked group, the names of the group's runs
    (its `stack.json`)."""

    state: str
    group: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Unit:
    """What one worker process trains: one run, or a stack of runs that differ only in seed."""

    name: str
    runs: tuple[SweepRun, ...]
    stacked: bool

    @property
    def seeds(self) -> tuple[int, ...]:
        return tuple(r.config.seed for r in self.runs)


def group_key(config: TrainConfig) -> str:
    """What runs of one stack share: everything but the seed (as config.yaml would say it)."""
    from mintime.config import dump_config

    return dump_config(config.replace(seed=0))


def seed_range(seeds: Sequence[int]) -> str:
    """Seeds as people write them: `0-3` when consecutive, else `0, 5, 7`."""
    seeds = list(seeds)
    if len(seeds) > 1 and seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]}"
    return ", ".join(map(str, seeds))


def stack_name(runs: Sequence[SweepRun]) -> str:
    """A stack's name: its runs' name with the seeds as a range (`time_limit=20,seed=0-3`);
    a stack of one run has the run's name."""
    if len(runs) == 1 or "seed" not in runs[0].values:
        return runs[0].name
    label = seed_range([r.config.seed for r in runs]).replace(", ", "+")
    return ",".join(f"seed={label}" if k == "seed" else f"{k}={name_value(v)}"
                    for k, v in runs[0].values.items())


def plan_units(runs: Sequence[SweepRun], disk: Mapping[str, OnDisk], batched: bool,
               max_stack: int | None = None,
               stack_refusal: Callable[[TrainConfig], str | None] = lambda config: None,
               ) -> tuple[list[Unit], list[str]]:
    """The units to train, in grid order (a group's stacks where its first run is, in seed
    order), and the warnings to print (one line per group that cannot be stacked). See the
    module docstring."""
    # Units in grid order; with `batched`, a group's units at its first run's place, by seed.
    first: dict[str, int] = {}
    for i, run in enumerate(runs):
        first.setdefault(group_key(run.config) if batched else run.name, i)
    index = {r.name: (first[group_key(r.config)], r.config.seed) if batched else (first[r.name], 0)
             for r in runs}
    by_name = {r.name: r for r in runs}
    units: list[tuple[tuple[int, int], Unit]] = []  # (place, unit)
    placed: set[str] = set()
    for run in runs:  # recorded groups first: they resume as they were
        here = disk[run.name]
        if here.state == "done" or here.group is None or run.name in placed:
            continue
        members = [by_name[n] for n in here.group if n in by_name]
        if run.name not in here.group:
            members = [run]  # a stack.json that does not name its own run: train_stacked says
        placed.update(m.name for m in members)
        units.append((min(index[m.name] for m in members),
                      Unit(stack_name(members), tuple(members), stacked=True)))
    groups: dict[str, list[SweepRun]] = {}
    for run in runs:
        here = disk[run.name]
        if here.state == "done" or run.name in placed:
            continue
        if not batched or here.state == "partial":  # an ordinary run, resumed alone
            units.append((index[run.name], Unit(run.name, (run,), stacked=False)))
            continue
        groups.setdefault(group_key(run.config), []).append(run)
    warnings = []
    for members in groups.values():
        refusal = stack_refusal(members[0].config)
        if refusal is not None:
            warnings.append(f"{stack_name(members)}: cannot be stacked ({refusal}); trained "
                            f"one run at a time")
            units += [(index[r.name], Unit(r.name, (r,), stacked=False)) for r in members]
            continue
        members = sorted(members, key=lambda r: r.config.seed)
        size = max_stack or len(members)
        for start in range(0, len(members), size):
            chunk = members[start:start + size]
            units.append((index[chunk[0].name],
                          Unit(stack_name(chunk), tuple(chunk), stacked=True)))
    units.sort(key=lambda item: item[0])
    return [unit for _, unit in units], warnings
