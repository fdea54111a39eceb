"""`mintime sweep`: many training runs from one base config and a grid, locally or on Ray.

A sweep file holds a base config (any `TrainConfig` fields) and a grid (field -> list of values);
every combination of grid values, in grid order, is one run::

    base: {env: reacher-easy, steps: 100000, time_limit: 1000}
    grid: {formulation: [min-time, guiding, contact], seed: [0, 1, 2]}

The package, one concept a module:

- `spec`: the grid spec (`SweepSpec`, `load_sweep`, `as_spec`, `expand` into named `SweepRun`s);
- `stacking`: `--batched`, which runs train together as one stack of seeds (`plan_units`);
- `worker`: one unit in a worker process (`run_task`: `run_one` trains, resumes or skips a
  run, `run_stack` a stack of seeds), and the one place the sweep reaches the trainer
  (`worker.trainer`);
- `backends`: where units execute (a `spawn`ed process per unit, or a Ray task per unit);
- `scheduler`: which runs to start, skip or resume, `workers` at a time, stopping on SIGINT /
  SIGTERM, and the sweep directory (`sweep.yaml`, `sweep.csv`, `runs/`, `logs/`, `errors/`);
- `command`: the CLI command (`add_arguments`, `command`, `format_table`).

See docs/sweeps.md.
"""

from mintime.sweep.backends import BACKENDS
from mintime.sweep.command import add_arguments, command, format_table
from mintime.sweep.scheduler import (
    FINISHED,
    INDEX_COLUMNS,
    STATUSES,
    RunResult,
    StackResult,
    SweepResult,
    read_index,
    run_sweep,
)
from mintime.sweep.spec import SweepRun, SweepSpec, as_spec, expand, load_sweep
from mintime.sweep.stacking import OnDisk, Unit, plan_units
from mintime.sweep.worker import run_one, run_stack, run_task

__all__ = [
    "BACKENDS", "FINISHED", "INDEX_COLUMNS", "STATUSES", "OnDisk", "RunResult", "StackResult",
    "SweepResult", "SweepRun", "SweepSpec", "Unit", "add_arguments", "as_spec", "command",
    "expand", "format_table", "load_sweep", "plan_units", "read_index", "run_one", "run_stack",
    "run_sweep", "run_task",
]
