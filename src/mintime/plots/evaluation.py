"""The `--kind evaluation` figure: steps to goal and steps on goal (`evaluation.csv`, written by
`mintime evaluate`) per group, bars of the across-seed mean of per-run means, with bootstrap
intervals."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mintime.errors import UserError
from mintime.figures import new_figure
from mintime.plots.outputs import check_out, csv_row, write_outputs
from mintime.plots.runs import find_runs, group_field, group_runs, run_envs
from mintime.plots.series import CI_METHOD, CONFIDENCE, Y_LABELS
from mintime.plots.tables import number, read_table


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
    rows = read_table(path, EVALUATION_COLUMNS)
    if not rows:
        raise UserError(f"{path}: no episodes")
    cells = np.array([[number(path, i, c, r[c]) for c in EVALUATION_COLUMNS]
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

    out_png = check_out(out_png)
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
        rows.extend(csv_row(label, name, n, float(m), float(lo), float(hi))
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
        ax.set_title(Y_LABELS[metric] + (" (episodes that reached it)"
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
    fig.suptitle(title or f"{run_envs(runs)}: evaluation of each run's latest snapshot ({at}), "
                 f"by {group_field(group)}")
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    write_outputs(out_png, fig, rows,
                   [run / "evaluation.csv" for run in runs])
    return rows


