"""One run's series (`--y`: a column of `episodes.csv`, or an evaluation return of `eval.csv`)
and a group's common step grid, on which the runs' values are resampled before the bootstrap.

The grid rule (one grid per group, shared by its runs): from the first step at which every run
has a value (the largest first step) to the largest step every run reached (the smallest last
step), `GRID_POINTS` evenly spaced steps rounded to integers (fewer when the span is shorter).
A run's value at grid point g_k is the mean of its values logged at steps in (g_{k-1}, g_k]
(for the first point: all values at steps <= g_0); a bin without any carries the previous
point's value forward.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mintime.errors import UserError
from mintime.plots.tables import number, read_table

#: Points of a curve's common step grid (fewer when the runs span fewer steps).
GRID_POINTS = 100
#: The confidence level and SciPy method of every interval drawn (see `mintime.stats`).
CONFIDENCE = 0.95
CI_METHOD = "BCa"
#: The columns of `episodes.csv` that `--y` can name (`step` is the x axis).
EPISODE_Y = ("return", "length", "timeouts", "steps_to_goal", "steps_on_goal")
#: `--y eval-FORMULATION`: the `return_mean` of that scored formulation's rows of `eval.csv`.
EVAL_FORMULATIONS = ("guiding", "contact", "min-time")
EVAL_Y = tuple(f"eval-{f}" for f in EVAL_FORMULATIONS)
Y_VALUES = EPISODE_Y + EVAL_Y
#: The columns of `eval.csv` (one row per evaluation step and scored formulation, written by
#: training with --eval-every and by `mintime evaluate --formulation`) the eval curves read.
EVAL_CSV_COLUMNS = ("step", "formulation", "return_mean")
#: An axis label for each column of `EPISODE_Y`.
Y_LABELS = {
    "return": "return per task episode",
    "length": "task-episode length (steps)",
    "timeouts": "timeouts per task episode",
    "steps_to_goal": "steps to goal",
    "steps_on_goal": "steps on goal",
}


class NoValues(UserError):
    """A run that has no value of `--y` yet (e.g. no finished task episode, common for
    minimum-time early in training): left out of a curve, not an error of the input."""


def run_series(run_dir: Path, y: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one run for `--y y`, in step order, cells without a value dropped.

    `y` in `EPISODE_Y`: that column of `episodes.csv` (e.g. `steps_to_goal` is empty for an
    episode that never reached the goal: such episodes have no value and are left out).
    `y` in `EVAL_Y`: `return_mean` of `eval.csv`'s rows of that formulation. A run without
    any value raises `NoValues` (a UserError); a missing or corrupt file, UserError.
    """
    run_dir = Path(run_dir)
    if y in EVAL_Y:
        path, column = run_dir / "eval.csv", "return_mean"
        formulation = y.removeprefix("eval-")
        rows = read_table(path, EVAL_CSV_COLUMNS)
        numbered = [(i, r) for i, r in enumerate(rows, start=2)
                    if r["formulation"] == formulation]
        what = f"rows of formulation {formulation}"
    elif y in EPISODE_Y:
        path, column = run_dir / "episodes.csv", y
        numbered = list(enumerate(read_table(path, ("step", y)), start=2))
        what = "episodes"
    else:
        raise UserError(f"unknown --y {y!r}; valid: {', '.join(Y_VALUES)}")
    steps = np.array([number(path, i, "step", r["step"]) for i, r in numbered])
    values = np.array([number(path, i, column, r[column]) for i, r in numbered])
    if np.isnan(steps).any():
        raise UserError(f"{path}: a row without a step (a corrupt file?)")
    keep = ~np.isnan(values)
    if not keep.any():
        raise NoValues(f"{path}: no {what} with a {column} value")
    order = np.argsort(steps[keep], kind="stable")
    return steps[keep][order], values[keep][order]


def common_grid(series: Sequence[tuple[np.ndarray, np.ndarray]],
                points: int = GRID_POINTS) -> np.ndarray:
    """The group's step grid: from the largest first step to the smallest last step of
    `series` ((steps, values) per run, steps sorted), `points` integer steps (fewer, all
    distinct, when the span is shorter). Raises UserError when the runs do not overlap."""
    start = max(float(steps[0]) for steps, _ in series)
    end = min(float(steps[-1]) for steps, _ in series)
    if start > end:
        raise UserError(f"the runs do not overlap in step (one starts at {start:g}, another "
                        f"ends at {end:g})")
    return np.unique(np.rint(np.linspace(start, end, max(points, 1))))


def resample(steps: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """One run's values on `grid`: the mean of the values at steps in (grid[k-1], grid[k]]
    (all steps <= grid[0] for the first point), the previous point's value where none.

    Values after grid[-1] are not used. Needs steps[0] <= grid[0] (as `common_grid` makes).
    """
    steps = np.asarray(steps, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if steps.size == 0 or steps.min() > grid[0]:
        raise ValueError("resample needs a value at or before the first grid point")
    bins = np.searchsorted(grid, steps, side="left")  # grid[k-1] < step <= grid[k] -> k
    inside = bins < len(grid)
    sums = np.bincount(bins[inside], weights=values[inside], minlength=len(grid))
    counts = np.bincount(bins[inside], minlength=len(grid))
    filled = np.flatnonzero(counts)
    # Carry forward: each point takes the value of the last non-empty bin at or before it.
    last = filled[np.searchsorted(filled, np.arange(len(grid)), side="right") - 1]
    return sums[last] / counts[last]


def rolling_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last `window` values at each point (fewer at the start)."""
    sums = np.cumsum(np.insert(values, 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(idx - window, 0)
    return (sums[idx] - sums[lo]) / (idx - lo)
