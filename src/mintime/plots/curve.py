"""The `--kind curve` figure (`curves`: a column against step, the mean across each group's runs
on the group's common grid with a bootstrap band) and one run's learning curve
(`learning_curve`, drawn by training into its run directory)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mintime.errors import UserError
from mintime.figures import figure_bytes, new_figure
from mintime.files import atomic_write_bytes, read_csv
from mintime.plots.outputs import check_out, csv_row, write_outputs
from mintime.plots.runs import find_runs, group_field, group_runs, run_envs
from mintime.plots.series import (
    CI_METHOD,
    CONFIDENCE,
    EVAL_Y,
    GRID_POINTS,
    Y_LABELS,
    Y_VALUES,
    NoValues,
    common_grid,
    resample,
    rolling_mean,
    run_series,
)


def learning_curve(episodes_csv: Path, out_png: Path, title: str, window: int = 20) -> bool:
    """Return per task episode against `step`, with a rolling mean. False if no episodes."""
    rows = read_csv(episodes_csv)
    if not rows:
        return False
    step = np.array([float(r["step"]) for r in rows])
    ret = np.array([float(r["return"]) for r in rows])
    fig, ax = new_figure((7, 4), dpi=100)
    ax.plot(step, ret, ".", alpha=0.25, label="task episode")
    ax.plot(step, rolling_mean(ret, window), "-", lw=2, label=f"mean of last {window}")
    ax.set_xlabel("step (env steps + reset penalties)")
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    atomic_write_bytes(out_png, figure_bytes(fig, "png"))
    return True


def curves(run_dirs: Sequence[Path], y: str, group: str, out_png: Path,
           title: str | None = None, points: int = GRID_POINTS,
           left_out: list[Path] | None = None) -> list[dict]:
    """The `--kind curve` figure: `y` against step, the mean across the runs of each group on
    the group's common grid, with a 95% bootstrap CI band; writes `out_png` and its CSV.

    `run_dirs` may also hold folders of runs (see `find_runs`). A run with no value of `y` yet
    (no finished task episode: `NoValues`) is left out of its group and appended to
    `left_out` where given; UserError if no run has one. Returns the CSV's rows: one per group
    and grid point, {"group", "x" (the step, int), "n" (runs), "mean", "ci_low", "ci_high"}
    (the bounds None with one run).
    """
    from mintime.stats import bootstrap_ci

    if y not in Y_VALUES:
        raise UserError(f"unknown --y {y!r}; valid: {', '.join(Y_VALUES)}")
    out_png = check_out(out_png)
    found = find_runs(run_dirs)
    series_of, empty = runs_with_values(found, y)
    if not series_of:
        raise UserError(f"no run has a {y} value yet ({next(iter(empty.values()))})")
    if left_out is not None:
        left_out.extend(empty)
    runs = list(series_of)
    groups = group_runs(runs, group)
    rows: list[dict] = []
    drawn = []
    for label, members in groups.items():
        series = [series_of[run] for run in members]
        try:
            grid = common_grid(series, points)
        except UserError as error:
            raise UserError(f"group {label}: {error}") from None
        matrix = np.stack([resample(s, v, grid) for s, v in series])  # (runs, points)
        mean, low, high = bootstrap_ci(matrix, axis=0, confidence=CONFIDENCE, method=CI_METHOD)
        n = len(members)
        rows.extend(csv_row(label, int(x), n, m, lo, hi)
                     for x, m, lo, hi in zip(grid, mean, low, high, strict=True))
        drawn.append((label, n, grid, mean, low, high))

    fig, ax = new_figure((8, 4.5), dpi=100)
    for label, n, grid, mean, low, high in drawn:
        (line,) = ax.plot(grid, mean, "-", lw=2, label=f"{label}: {_n_and_ci(n)}")
        if n > 1:
            ax.fill_between(grid, low, high, color=line.get_color(), alpha=0.2, lw=0)
    ax.set_xlabel("step (env steps + reset penalties)")
    ax.set_ylabel(_y_label(y))
    ax.set_title(title or f"{run_envs(runs)}: {_y_label(y)} by {group_field(group)}")
    ax.legend(title=group_field(group), loc="best", fontsize="small")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    write_outputs(out_png, fig, rows, _inputs(found, y))
    return rows


def runs_with_values(runs: Sequence[Path], y: str) -> tuple[dict[Path, tuple],
                                                        dict[Path, NoValues]]:
    """Each run's series of `y` (`run_series`) where it has one, and why each other run has
    none yet (`NoValues`: no finished task episode, no evaluation of that formulation)."""
    series: dict[Path, tuple] = {}
    empty: dict[Path, NoValues] = {}
    for run in runs:
        try:
            series[run] = run_series(run, y)
        except NoValues as error:
            empty[run] = error
    return series, empty


def _y_label(y: str) -> str:
    if y in EVAL_Y:
        return f"evaluation return ({y.removeprefix('eval-')} formulation)"
    return Y_LABELS[y]


def _n_and_ci(n: int) -> str:
    if n < 2:
        return "n=1, mean only (no CI)"
    return f"n={n}, mean, {CONFIDENCE:.0%} bootstrap CI ({CI_METHOD})"


def _inputs(runs: Sequence[Path], y: str) -> list[Path]:
    name = "eval.csv" if y in EVAL_Y else "episodes.csv"
    return [run / name for run in runs]

