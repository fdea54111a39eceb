"""Figures read from run directories (never from a live loop): `mintime plot`.

Three kinds of figure, each written with the numbers behind it (`FILE.csv`, columns
`group, x, n, mean, ci_low, ci_high`):

- `curves`: a column of `episodes.csv` (or an evaluation return of `eval.csv`) against `step`,
  the mean across the runs (seeds) of each group on a common grid of steps, with a 95%
  bootstrap confidence interval band;
- `evaluation_bars`: steps to goal and steps on goal (`evaluation.csv`, `mintime evaluate`) per
  group, bars of the across-seed mean of per-run means, with bootstrap intervals;
- `hits_histogram`: the initial policy's target hits per time limit (`hits.csv`, `mintime
  hits`), grouped bars per env, with bootstrap intervals across seeds.

The grid rule (one grid per group, shared by its runs): from the first step at which every run
has a value (the largest first step) to the largest step every run reached (the smallest last
step), `GRID_POINTS` evenly spaced steps rounded to integers (fewer when the span is shorter).
A run's value at grid point g_k is the mean of its values logged at steps in (g_{k-1}, g_k]
(for the first point: all values at steps <= g_0); a bin without any carries the previous
point's value forward. The interval at each point is `mintime.stats.bootstrap_ci` across the
runs (BCa, 9999 seeded resamples, one vectorised `scipy.stats.bootstrap` call per group).
See docs/plots.md.

Input errors (no runs, an unknown column or config field, a missing or corrupt file, an --out
that cannot be written) raise `UserError` before anything is written; the figure and its CSV
are written together at the end, each atomically (temporary file, fsync, rename).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import math
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mintime.errors import UserError
from mintime.figures import figure_bytes, new_figure
from mintime.files import atomic_write_bytes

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
KINDS = ("curve", "evaluation", "hits")
CSV_COLUMNS = ("group", "x", "n", "mean", "ci_low", "ci_high")
#: The columns of `eval.csv` (one row per evaluation step and scored formulation, written by
#: training with --eval-every and by `mintime evaluate --formulation`) the eval curves read.
EVAL_CSV_COLUMNS = ("step", "formulation", "return_mean")
#: The columns of `hits.csv` (written by `mintime hits`) the hit histogram reads.
HITS_CSV_COLUMNS = ("env", "time_limit", "seed", "target_hits")
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")

_Y_LABELS = {
    "return": "return per task episode",
    "length": "task-episode length (steps)",
    "timeouts": "timeouts per task episode",
    "steps_to_goal": "steps to goal",
    "steps_on_goal": "steps on goal",
}


def rolling_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last `window` values at each point (fewer at the start)."""
    sums = np.cumsum(np.insert(values, 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(idx - window, 0)
    return (sums[idx] - sums[lo]) / (idx - lo)


def learning_curve(episodes_csv: Path, out_png: Path, title: str, window: int = 20) -> bool:
    """Return per task episode against `step`, with a rolling mean. False if no episodes."""
    from mintime.files import read_csv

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


# -- finding and grouping runs -------------------------------------------------------------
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


# -- reading files --------------------------------------------------------------------------
def _read_table(path: Path, columns: Sequence[str]) -> list[dict[str, str]]:
    """The rows of a CSV file that must have `columns` (UserError if missing or unreadable)."""
    if not path.is_file():
        raise UserError(f"{path} not found")
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            header = reader.fieldnames or []
            missing = [c for c in columns if c not in header]
            if missing:
                raise UserError(f"{path}: no column {', '.join(missing)} (a corrupt or foreign "
                                f"file?)")
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise UserError(f"{path}: unreadable ({error})") from None
    for line, row in enumerate(rows, start=2):
        if None in row or any(row[c] is None for c in columns):
            raise UserError(f"{path}, line {line}: wrong number of fields (a corrupt file?)")
    return rows


def _number(path: Path, line: int, column: str, text: str) -> float:
    """A numeric cell; NaN for an empty one (no value), UserError for anything else."""
    text = text.strip()
    if not text:
        return math.nan
    try:
        value = float(text)
    except ValueError:
        raise UserError(f"{path}, line {line}: {column} {text!r} is not a number") from None
    if math.isinf(value):
        raise UserError(f"{path}, line {line}: {column} is {text}")
    return value


def run_series(run_dir: Path, y: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one run for `--y y`, in step order, cells without a value dropped.

    `y` in `EPISODE_Y`: that column of `episodes.csv` (e.g. `steps_to_goal` is empty for an
    episode that never reached the goal: such episodes have no value and are left out).
    `y` in `EVAL_Y`: `return_mean` of `eval.csv`'s rows of that formulation.
    """
    run_dir = Path(run_dir)
    if y in EVAL_Y:
        path, column = run_dir / "eval.csv", "return_mean"
        formulation = y.removeprefix("eval-")
        rows = _read_table(path, EVAL_CSV_COLUMNS)
        numbered = [(i, r) for i, r in enumerate(rows, start=2)
                    if r["formulation"] == formulation]
        what = f"rows of formulation {formulation}"
    elif y in EPISODE_Y:
        path, column = run_dir / "episodes.csv", y
        numbered = list(enumerate(_read_table(path, ("step", y)), start=2))
        what = "episodes"
    else:
        raise UserError(f"unknown --y {y!r}; valid: {', '.join(Y_VALUES)}")
    steps = np.array([_number(path, i, "step", r["step"]) for i, r in numbered])
    values = np.array([_number(path, i, column, r[column]) for i, r in numbered])
    if np.isnan(steps).any():
        raise UserError(f"{path}: a row without a step (a corrupt file?)")
    keep = ~np.isnan(values)
    if not keep.any():
        raise UserError(f"{path}: no {what} with a {column} value")
    order = np.argsort(steps[keep], kind="stable")
    return steps[keep][order], values[keep][order]


# -- curves ----------------------------------------------------------------------------------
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


def curves(run_dirs: Sequence[Path], y: str, group: str, out_png: Path,
           title: str | None = None, points: int = GRID_POINTS) -> list[dict]:
    """The `--kind curve` figure: `y` against step, the mean across the runs of each group on
    the group's common grid, with a 95% bootstrap CI band; writes `out_png` and its CSV.

    `run_dirs` may also hold folders of runs (see `find_runs`). Returns the CSV's rows: one per
    group and grid point, {"group", "x" (the step, int), "n" (runs), "mean", "ci_low",
    "ci_high"} (the bounds None with one run).
    """
    from mintime.stats import bootstrap_ci

    if y not in Y_VALUES:
        raise UserError(f"unknown --y {y!r}; valid: {', '.join(Y_VALUES)}")
    out_png = _check_out(out_png)
    runs = find_runs(run_dirs)
    groups = group_runs(runs, group)
    rows: list[dict] = []
    drawn = []
    for label, members in groups.items():
        series = [run_series(run, y) for run in members]
        try:
            grid = common_grid(series, points)
        except UserError as error:
            raise UserError(f"group {label}: {error}") from None
        matrix = np.stack([resample(s, v, grid) for s, v in series])  # (runs, points)
        mean, low, high = bootstrap_ci(matrix, axis=0, confidence=CONFIDENCE, method=CI_METHOD)
        n = len(members)
        rows.extend(_row(label, int(x), n, m, lo, hi)
                     for x, m, lo, hi in zip(grid, mean, low, high, strict=True))
        drawn.append((label, n, grid, mean, low, high))

    fig, ax = new_figure((8, 4.5), dpi=100)
    for label, n, grid, mean, low, high in drawn:
        (line,) = ax.plot(grid, mean, "-", lw=2, label=f"{label}: {_n_and_ci(n)}")
        if n > 1:
            ax.fill_between(grid, low, high, color=line.get_color(), alpha=0.2, lw=0)
    ax.set_xlabel("step (env steps + reset penalties)")
    ax.set_ylabel(_y_label(y))
    ax.set_title(title or f"{_envs(runs)}: {_y_label(y)} by {group_field(group)}")
    ax.legend(title=group_field(group), loc="best", fontsize="small")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _write_outputs(out_png, _render(fig, out_png), rows, _inputs(runs, y))
    return rows


def _y_label(y: str) -> str:
    if y in EVAL_Y:
        return f"evaluation return ({y.removeprefix('eval-')} formulation)"
    return _Y_LABELS[y]


def _n_and_ci(n: int) -> str:
    if n < 2:
        return "n=1, mean only (no CI)"
    return f"n={n}, mean, {CONFIDENCE:.0%} bootstrap CI ({CI_METHOD})"


def _envs(runs: Sequence[Path]) -> str:
    from mintime.config import load_config

    return ", ".join(sorted({load_config(run / "config.yaml").env for run in runs}))


def _inputs(runs: Sequence[Path], y: str) -> list[Path]:
    name = "eval.csv" if y in EVAL_Y else "episodes.csv"
    return [run / name for run in runs]


def _row(group: str, x: Any, n: int, mean: float, low: float, high: float) -> dict[str, Any]:
    def value(v: float) -> float | None:
        return None if math.isnan(v) else float(v)

    return {"group": group, "x": x, "n": int(n), "mean": value(mean), "ci_low": value(low),
            "ci_high": value(high)}


# -- evaluation bars -----------------------------------------------------------------------
@dataclasses.dataclass
class RunEvaluation:
    """One run's `evaluation.csv` (its latest snapshot's rows), summarised."""

    snapshot_step: int
    episodes: int
    reached: int  # episodes that reached the goal
    steps_to_goal: float  # mean over the episodes that reached it; NaN if none did
    steps_on_goal: float  # mean over all episodes

    @property
    def never_reached(self) -> int:
        return self.episodes - self.reached


def run_evaluation(run_dir: Path) -> RunEvaluation:
    """Summarise a run's `evaluation.csv`; the rows of its largest `snapshot_step` if it holds
    several."""
    from mintime.evaluate import EVALUATION_COLUMNS

    path = Path(run_dir) / "evaluation.csv"
    rows = _read_table(path, EVALUATION_COLUMNS)
    if not rows:
        raise UserError(f"{path}: no episodes")
    cells = np.array([[_number(path, i, c, r[c]) for c in EVALUATION_COLUMNS]
                      for i, r in enumerate(rows, start=2)])
    snapshot, to_goal, on_goal = cells[:, 0], cells[:, 2], cells[:, 3]
    if np.isnan(snapshot).any() or np.isnan(on_goal).any():
        raise UserError(f"{path}: a row without snapshot_step or steps_on_goal (corrupt?)")
    latest = snapshot == snapshot.max()
    to_goal, on_goal = to_goal[latest], on_goal[latest]
    reached = ~np.isnan(to_goal)
    return RunEvaluation(
        snapshot_step=int(snapshot.max()), episodes=int(latest.sum()), reached=int(reached.sum()),
        steps_to_goal=float(to_goal[reached].mean()) if reached.any() else math.nan,
        steps_on_goal=float(on_goal.mean()))


def evaluation_bars(run_dirs: Sequence[Path], group: str, out_png: Path,
                    title: str | None = None) -> list[dict]:
    """The `--kind evaluation` figure: steps to goal and steps on goal (two panels), a bar per
    group: the mean across its runs of each run's mean, with a 95% bootstrap CI.

    Steps to goal averages the episodes that reached the goal; how many did not is written
    above each bar and in the CSV (x = "never_reached_fraction": the across-seed mean of each
    run's fraction of episodes that never reached the goal). A run none of whose episodes
    reached the goal has no steps to goal and is not in that bar's n. Returns the CSV rows
    (x = "steps_to_goal", "steps_on_goal", "never_reached_fraction" per group).
    """
    from mintime.stats import bootstrap_ci

    out_png = _check_out(out_png)
    runs = find_runs(run_dirs)
    groups = group_runs(runs, group)
    rows: list[dict] = []
    bars = []
    snapshots: set[int] = set()
    for label, members in groups.items():
        evals = [run_evaluation(run) for run in members]
        to_goal = np.array([e.steps_to_goal for e in evals])
        to_goal = to_goal[~np.isnan(to_goal)]
        on_goal = np.array([e.steps_on_goal for e in evals])
        never = np.array([e.never_reached / e.episodes for e in evals])
        summary = {name: (sample.size, *bootstrap_ci(sample, method=CI_METHOD))
                   for name, sample in (("steps_to_goal", to_goal), ("steps_on_goal", on_goal),
                                        ("never_reached_fraction", never))}
        rows.extend(_row(label, name, n, float(m), float(lo), float(hi))
                    for name, (n, m, lo, hi) in summary.items())
        bars.append((label, summary, sum(e.never_reached for e in evals),
                     sum(e.episodes for e in evals)))
        snapshots.update(e.snapshot_step for e in evals)

    fig, axes = new_figure((max(7.0, 2.2 + 1.3 * len(bars)), 4.8), dpi=100, ncols=2)
    x = np.arange(len(bars))
    ci_handle = None
    for ax, metric in zip(axes, ("steps_to_goal", "steps_on_goal"), strict=True):
        cells = [b[1][metric] for b in bars]  # (n, mean, low, high) per group
        means = np.array([c[1] for c in cells], dtype=np.float64)
        highs = np.array([c[3] for c in cells], dtype=np.float64)
        err = np.array([[c[1] - c[2], c[3] - c[1]] for c in cells], dtype=np.float64).T
        ax.bar(x, np.nan_to_num(means), color=[f"C{i}" for i in range(len(bars))], alpha=0.8)
        shown = ~np.isnan(err).any(axis=0)
        if shown.any():
            ci_handle = ax.errorbar(x[shown], means[shown], yerr=err[:, shown], fmt="none",
                                    ecolor="black", capsize=5)
        ax.set_xticks(x, [f"{b[0]}\nn={c[0]}" + (" (no CI)" if c[0] == 1 else "")
                          for b, c in zip(bars, cells, strict=True)])
        ax.set_title(_Y_LABELS[metric] + (" (episodes that reached it)"
                                          if metric == "steps_to_goal" else ""))
        ax.set_ylabel("steps")
        ax.set_xlabel(group_field(group))
        ax.grid(alpha=0.3, axis="y")
        top = float(np.nanmax(np.concatenate([means, highs, [0.0]]))) or 1.0
        ax.set_ylim(0, 1.25 * top)
        if metric == "steps_to_goal":  # the episodes left out, always shown
            for i, (_, _, never, total) in enumerate(bars):
                height = np.nanmax([means[i], highs[i], 0.0])
                ax.text(i, height + 0.02 * top, f"never reached:\n{never} of {total} episodes",
                        ha="center", va="bottom", fontsize="x-small")
    if ci_handle is not None:
        fig.legend([ci_handle], [f"mean across runs of per-run means, {CONFIDENCE:.0%} "
                                 f"bootstrap CI ({CI_METHOD})"],
                   loc="lower center", fontsize="small", frameon=False)
    at = (f"step {min(snapshots):,}" if len(snapshots) == 1
          else f"steps {min(snapshots):,} to {max(snapshots):,}")
    fig.suptitle(title or f"{_envs(runs)}: evaluation of each run's latest snapshot ({at}), "
                 f"by {group_field(group)}")
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    _write_outputs(out_png, _render(fig, out_png), rows,
                   [run / "evaluation.csv" for run in runs])
    return rows


# -- the hit histogram -----------------------------------------------------------------------
def find_hits_csvs(paths: Iterable[str | Path]) -> list[Path]:
    """`hits.csv` files: each path itself if it is a file, else every one under it (a `mintime
    hits --out` folder, a run's `hits/`, a folder of them). UserError if none is found."""
    paths = [Path(p) for p in paths]
    found: list[Path] = []
    for path in paths:
        if path.is_file():
            found.append(path)
        elif path.is_dir():
            found.extend(sorted(p for p in path.rglob("hits.csv") if p.is_file()))
        else:
            raise UserError(f"{path} not found")
    if not found:
        raise UserError(f"no hits.csv found in {', '.join(str(p) for p in paths)}")
    unique = {p.resolve(): p for p in found}
    return list(unique.values())


def read_hits(hits_csvs: Sequence[Path]) -> dict[str, dict[int, dict[int, int]]]:
    """Target hits as {env: {time_limit: {seed: hits}}} from `hits.csv` files.

    The same (env, time limit, seed) in two files must have the same count (the diagnostic is
    deterministic; a copy is fine, two different protocols are an error)."""
    counts: dict[str, dict[int, dict[int, int]]] = {}
    source: dict[tuple[str, int, int], Path] = {}
    for path in map(Path, hits_csvs):
        for line, row in enumerate(_read_table(path, HITS_CSV_COLUMNS), start=2):
            numbers = [_number(path, line, c, row[c]) for c in ("time_limit", "seed",
                                                                 "target_hits")]
            if any(math.isnan(v) or v != int(v) for v in numbers):
                raise UserError(f"{path}, line {line}: time_limit, seed and target_hits must be "
                                f"integers")
            time_limit, seed, hits = map(int, numbers)
            env = row["env"]
            cell = counts.setdefault(env, {}).setdefault(time_limit, {})
            if seed in cell and cell[seed] != hits:
                raise UserError(f"{path} and {source[env, time_limit, seed]} disagree on {env}, "
                                f"time limit {time_limit}, seed {seed} (different protocols?)")
            cell[seed] = hits
            source.setdefault((env, time_limit, seed), path)
    if not counts:
        raise UserError(f"no rows in {', '.join(str(p) for p in hits_csvs)}")
    return counts


def hits_histogram(hits_csvs: Sequence[Path], out_png: Path,
                   title: str | None = None) -> list[dict]:
    """The `--kind hits` figure: mean target hits of the initial policy per time limit, bars
    grouped per env, the time limits as evenly spaced categories, with a 95% bootstrap CI
    across seeds. Returns the CSV rows: group = env, x = time limit, n = seeds."""
    from mintime.stats import bootstrap_ci

    out_png = _check_out(out_png)
    counts = read_hits(hits_csvs)
    envs = sorted(counts)
    limits = sorted({t for env in envs for t in counts[env]})
    rows: list[dict] = []
    table: dict[str, dict[int, tuple[int, float, float, float]]] = {}
    for env in envs:
        table[env] = {}
        for t in sorted(counts[env]):
            sample = np.array(list(counts[env][t].values()), dtype=np.float64)
            mean, low, high = (float(v) for v in bootstrap_ci(sample, method=CI_METHOD))
            table[env][t] = (sample.size, mean, low, high)
            rows.append(_row(env, t, sample.size, mean, low, high))

    width_in = min(12.0, max(7.0, 0.4 * len(limits) * len(envs) + 2.0))
    fig, ax = new_figure((width_in, 4.5), dpi=100)
    width = 0.8 / len(envs)
    for k, env in enumerate(envs):
        position = {t: i for i, t in enumerate(limits)}
        ts = sorted(table[env])
        x = np.array([position[t] for t in ts]) - 0.4 + width * (k + 0.5)
        n, mean, low, high = (np.array(v) for v in zip(*(table[env][t] for t in ts),
                                                       strict=True))
        sizes = sorted(set(n.tolist()))
        n_text = str(sizes[0]) if len(sizes) == 1 else f"{sizes[0]}-{sizes[-1]}"
        ci = (f"{CONFIDENCE:.0%} bootstrap CI ({CI_METHOD})" if sizes[-1] > 1
              else "mean only (no CI)")
        ax.bar(x, mean, width, color=f"C{k}", alpha=0.85,
               label=f"{env}: n={n_text} seeds, {ci}")
        err = np.vstack([mean - low, high - mean])
        shown = ~np.isnan(err).any(axis=0)
        if shown.any():
            ax.errorbar(x[shown], mean[shown], yerr=err[:, shown], fmt="none", ecolor="black",
                        capsize=3, lw=1)
    ax.set_xticks(np.arange(len(limits)), [str(t) for t in limits])
    ax.set_xlabel("time limit (steps)")
    ax.set_ylabel(_hits_label(hits_csvs))
    ax.set_title(title or "target hits of the initial policy per time limit")
    ax.legend(loc="best", fontsize="small")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    _write_outputs(out_png, _render(fig, out_png), rows, list(map(Path, hits_csvs)))
    return rows


def _hits_label(hits_csvs: Sequence[Path]) -> str:
    """"target hits per S steps" when every file's hits.json agrees on S."""
    import json

    budgets = set()
    for path in map(Path, hits_csvs):
        try:
            budgets.add(int(json.loads((path.parent / "hits.json").read_text())["steps"]))
        except (OSError, ValueError, KeyError, TypeError):
            return "target hits"
    return f"target hits per {budgets.pop():,} steps" if len(budgets) == 1 else "target hits"


# -- writing -----------------------------------------------------------------------------------
def _check_out(out: str | Path) -> Path:
    """Refuse an --out that cannot be written, before reading anything."""
    out = Path(out)
    if out.suffix.lower() not in FIGURE_SUFFIXES:
        raise UserError(f"--out {out}: the figure's name must end in "
                        f"{', '.join(FIGURE_SUFFIXES)} (its numbers go next to it, .csv)")
    for path in (out, out.with_suffix(".csv")):
        if path.is_dir():
            raise UserError(f"cannot write to --out {out}: {path} is a directory")
    from mintime.rundir import check_writable

    check_writable(out, out.parent)
    return out


def _render(fig: Any, out: Path) -> bytes:
    return figure_bytes(fig, out.suffix.lower().lstrip("."))


def csv_text(rows: Sequence[dict]) -> str:
    """`rows` as the plot CSV (`CSV_COLUMNS`; a None bound is an empty cell)."""
    def cell(value: Any) -> str:
        if value is None:
            return ""
        if isinstance(value, float):
            return repr(value)
        return str(value)

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    writer.writerows([cell(row[c]) for c in CSV_COLUMNS] for row in rows)
    return buffer.getvalue()


def _write_outputs(out_png: Path, figure: bytes, rows: Sequence[dict],
                   inputs: Sequence[Path]) -> None:
    """Write the figure and FILE.csv: both to temporary files first, then both renamed."""
    out_csv = out_png.with_suffix(".csv")
    read = {p.resolve() for p in inputs}
    for path in (out_png, out_csv):
        if path.resolve() in read:
            raise UserError(f"--out {out_png} would overwrite the input {path}")
    files = [(out_png, figure), (out_csv, csv_text(rows).encode())]
    temporary = [path.with_name(path.name + ".tmp") for path, _ in files]
    try:
        out_png.parent.mkdir(parents=True, exist_ok=True)
        for tmp, (_, data) in zip(temporary, files, strict=True):
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        for tmp, (path, _) in zip(temporary, files, strict=True):
            os.replace(tmp, path)
    except OSError as error:
        for tmp in temporary:
            tmp.unlink(missing_ok=True)
        raise UserError(f"cannot write --out {out_png}: {error.strerror or error}") from None


# -- the `mintime plot` command ------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of `mintime plot`; values are checked by `command` (one-line errors, status 2)."""
    parser.add_argument("dirs", nargs="+", metavar="DIR",
                        help="run directories, or folders holding them at any depth (sweeps); "
                        "for --kind hits: hits.csv files or folders holding them")
    parser.add_argument("--kind", default="curve", metavar="KIND",
                        help=f"{' | '.join(KINDS)} (default: %(default)s): learning curves, "
                        "evaluation bars (evaluation.csv), or the hit histogram (hits.csv)")
    parser.add_argument("--y", default=None, metavar="Y",
                        help=f"--kind curve: {' | '.join(Y_VALUES)} (default: return)")
    parser.add_argument("--group", default=None, metavar="FIELD",
                        help="config field that groups runs (seeds = runs in a group): "
                        "formulation, time_limit, env, ... (default: formulation; not for "
                        "--kind hits, which groups by env)")
    parser.add_argument("--out", metavar="FILE.png",
                        help="the figure; its numbers go to FILE.csv next to it")
    parser.add_argument("--title", default=None, help="the figure's title")


def command(args: argparse.Namespace) -> int:
    """`mintime plot`: draw one figure and write its CSV."""
    kinds: dict[str, Callable[[], list[dict]]] = {
        "curve": lambda: curves(args.dirs, args.y or "return", args.group or "formulation",
                                out, args.title),
        "evaluation": lambda: evaluation_bars(args.dirs, args.group or "formulation", out,
                                              args.title),
        "hits": lambda: hits_histogram(find_hits_csvs(args.dirs), out, args.title),
    }
    if args.kind not in kinds:
        raise UserError(f"unknown --kind {args.kind!r}; valid: {', '.join(KINDS)}")
    if not args.out:
        raise UserError("--out FILE.png is required")
    if args.y is not None and args.kind != "curve":
        raise UserError(f"--y applies to --kind curve only (not {args.kind})")
    if args.group is not None and args.kind == "hits":
        raise UserError("--kind hits groups by env; --group does not apply")
    out = _check_out(args.out)
    rows = kinds[args.kind]()
    groups = len({row["group"] for row in rows})
    print(f"wrote {out} and {out.with_suffix('.csv')} ({groups} group{'s' * (groups != 1)}, "
          f"{len(rows)} rows)")
    return 0
