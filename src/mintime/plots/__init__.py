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

The modules, bottom to top: `tables` (the CSV tables read, checked), `outputs` (the figure and
its CSV, written together), `runs` (finding run directories, grouping them by a config field),
`series` (one run's series, the group's common step grid and the resampling onto it), the
figure kinds `curve` (with one run's `learning_curve`), `evaluation` and `histogram`, and `cli`
(`mintime plot`: `add_arguments`, `command`). The interval at each point is
`mintime.stats.bootstrap_ci` across the runs (BCa, 9999 seeded resamples, one vectorised
`scipy.stats.bootstrap` call per group).
See docs/plots.md.

Input errors (no runs, an unknown column or config field, a missing or corrupt file, an --out
that cannot be written) raise `UserError` before anything is written; the figure and its CSV
are written together at the end, each atomically (temporary file, fsync, rename).
"""

from mintime.plots.cli import KINDS, add_arguments, command
from mintime.plots.curve import curves, learning_curve
from mintime.plots.evaluation import RunEvaluation, evaluation_bars, run_evaluation
from mintime.plots.histogram import (
    HITS_CSV_COLUMNS,
    find_hits_csvs,
    hits_histogram,
    hits_label,
    read_hits,
)
from mintime.plots.outputs import CSV_COLUMNS, FIGURE_SUFFIXES, csv_text
from mintime.plots.runs import find_runs, group_field, group_label, group_runs
from mintime.plots.series import (
    CI_METHOD,
    CONFIDENCE,
    EPISODE_Y,
    EVAL_CSV_COLUMNS,
    EVAL_FORMULATIONS,
    EVAL_Y,
    GRID_POINTS,
    Y_VALUES,
    NoValues,
    common_grid,
    resample,
    rolling_mean,
    run_series,
)

__all__ = [
    "CI_METHOD",
    "CONFIDENCE",
    "CSV_COLUMNS",
    "EPISODE_Y",
    "EVAL_CSV_COLUMNS",
    "EVAL_FORMULATIONS",
    "EVAL_Y",
    "FIGURE_SUFFIXES",
    "GRID_POINTS",
    "HITS_CSV_COLUMNS",
    "KINDS",
    "Y_VALUES",
    "NoValues",
    "RunEvaluation",
    "add_arguments",
    "command",
    "common_grid",
    "csv_text",
    "curves",
    "evaluation_bars",
    "find_hits_csvs",
    "find_runs",
    "group_field",
    "group_label",
    "group_runs",
    "hits_histogram",
    "hits_label",
    "learning_curve",
    "read_hits",
    "resample",
    "rolling_mean",
    "run_evaluation",
    "run_series",
]
