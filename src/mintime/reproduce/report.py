"""The report, `OUT/report.md`: its sections, its header and table of provenance (which sizes
are the paper's, which are mintime's), the figures drawn into it and the cells of its tables."""

from __future__ import annotations

import math
import os
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mintime.errors import UserError
from mintime.reproduce.settings import SEEDS, Settings


@dataclass
class Section:
    """Part of a report: a title, markdown lines, and whether every run in it finished."""

    title: str
    lines: list[str]
    failures: list[str]


def report_text(settings: Settings, sections: list[Section], failures: list[str],
            wall: float) -> str:
    import mintime

    lines = [f"# mintime reproduce {settings.study}", "",
             f"`{settings.command}`", "",
             f"mintime {mintime.__version__}, {time.strftime('%Y-%m-%d %H:%M %Z')}, "
             f"{platform.node() or 'this machine'} ({os.cpu_count()} CPU cores), "
             f"backend {settings.backend}, workers {settings.workers or 'all cores'}; "
             f"this invocation took {duration(wall)} (runs finished by an earlier invocation "
             "are reused, not retrained).", "",
             f"Scale {settings.scale:g} of the step budgets, {settings.seeds} seeds per curve"
             + (" (the paper: 30)." if settings.seeds != SEEDS else "."), ""]
    if settings.scale != 1.0:
        lines += [f"**A reduced-scale run** (`--scale {settings.scale:g}`): budgets are "
                  f"{settings.scale:g} of the defaults, so curves stop early; compare trends, "
                  "not final values, with the paper's figures.", ""]
    for section in sections:
        lines += [f"## {section.title}", "", *section.lines, ""]
    lines += ["## Sizes: the paper's and mintime's", "", *_provenance(settings.study), ""]
    if failures:
        lines += ["## Runs that did not finish", "", *[f"- {f}" for f in failures], ""]
    return "\n".join(lines)


def _provenance(study: str) -> list[str]:
    paper = "the paper"
    ours = "mintime's choice (the paper gives none)"
    rows = {
        "formulations": [
            ("30 seeds per curve", paper), ("500 x 5000-step final evaluation", paper),
            ("cross-formulation evaluation every 10K steps", paper),
            ("10 episodes per cross-formulation evaluation", ours),
            ("budgets 200K (Reacher-Easy), 500K (Reacher-Hard)", ours + "; Sec. 5's code's"),
            ("min-time time limit 1000, reset penalty 20", ours + "; the penalty is Sec. 3's "
             "example's"),
            ("min-time reacher goal with joint speeds <= (0.5, 1.2) rad/s", ours +
             " for Table 1's near-zero velocity"),
            ("SAC settings", "the paper (Appendix A.1)"),
        ],
        "timeouts": [
            ("30 seeds; time limits 50, 100, 500, 1000, 5000; budgets 200K / 500K / 300K; "
             "no velocity condition", "the paper's code (issue 5)"),
            ("20,000 warm-up steps", "the paper (Appendix A.1)"),
            ("reset penalty 20", "the paper's code"),
            ("hits: SAC's initial policy tanh(N(0, I)), 20K steps", "the paper (Sec. 5)"),
        ],
        "hits": [
            ("20K steps per count, the initial policy", "the paper (Sec. 5)"),
            ("time limits 1 to 5000, 30 seeds", ours),
            ("reset penalty 20, no velocity condition", "the paper's code"),
        ],
    }[study]
    return ["| setting | from |", "|---|---|", *[f"| {a} | {b} |" for a, b in rows]]


def draw(lines: list[str], name: str, plot: Any, *args: Any, **kwargs: Any) -> list[dict]:
    """Draw one figure and link it in `lines`; when its inputs cannot make it (at a small scale
    a run may finish no task episode), say so in `lines` instead. Its rows, or []."""
    from mintime.plots import curves

    left_out: list[Path] = []
    if plot is curves:
        kwargs = {**kwargs, "left_out": left_out}  # the runs with no value yet, named below
    try:
        rows = plot(*args, **kwargs)
    except UserError as error:
        lines.append(f"- {name}: not drawn ({error})")
        return []
    if left_out:
        lines.append(f"- {name}: {len(left_out)} of {len(args[0])} runs have no value yet (no "
                     f"finished task episode or evaluation) and are not in the curve: "
                     f"{', '.join(r.name for r in left_out)}")
    lines += [f"![{name}](figures/{name})", ""]
    return rows


def training_time(runs: Sequence[Path]) -> float:
    """Seconds of training of finished runs (their summary.json's wall_time), summed."""
    import json

    return sum(json.loads((run / "summary.json").read_text())["wall_time"] for run in runs
               if (run / "summary.json").is_file())


def last_points(rows: list[dict]) -> dict[str, dict]:
    """The last grid point of each group's curve."""
    last: dict[str, dict] = {}
    for row in rows:
        if row["group"] not in last or row["x"] >= last[row["group"]]["x"]:
            last[row["group"]] = row
    return last


def final_point_table(rows: list[dict], what: str, title: str) -> list[str]:
    out = [f"| {what} | step | runs | {title} |", "|---|---|---|---|"]
    for group, row in last_points(rows).items():
        out.append(f"| {group} | {row['x']:,} | {row['n']} | {ci(row)} |")
    return [*out, ""]


def ratio_line(env: str, cell: dict[tuple[str, str], dict]) -> str:
    try:
        guiding = cell[("guiding", "steps_to_goal")]["mean"]
        fast = cell[("min-time", "steps_to_goal")]["mean"]
        on = cell[("min-time", "steps_on_goal")]["mean"] - cell[("guiding", "steps_on_goal")][
            "mean"]
    except (KeyError, TypeError):
        return f"- {env}: no ratio (a formulation has no finished run or none reached the goal)"
    if guiding is None or fast is None or on is None:
        return f"- {env}: no ratio (a formulation's policies never reached the goal)"
    return (f"- {env}: steps to goal, guiding / min-time = {guiding / fast:.2f}x (the paper: "
            f"~3x Reacher-Easy, ~2x Reacher-Hard); steps on goal, min-time - guiding = "
            f"{on:+.0f} (the paper: over +500).")


def hits_vs_return(env: str, time_limits: Sequence[int], mean_hits: np.ndarray,
                    last: dict[str, dict], wall: float) -> str:
    from scipy import stats

    pairs = [(h, last[str(t)]["mean"]) for t, h in zip(time_limits, mean_hits, strict=True)
             if str(t) in last and last[str(t)]["mean"] is not None]
    text = f"- {env} ({duration(wall)}): "
    if len(pairs) < 3 or len({p[0] for p in pairs}) < 2 or len({p[1] for p in pairs}) < 2:
        return text + "too few distinct time limits for a rank correlation."
    rho = stats.spearmanr([p[0] for p in pairs], [p[1] for p in pairs]).statistic
    return (text + f"Spearman rank correlation between mean target hits and the final return "
            f"across time limits: {rho:+.2f} ({len(pairs)} time limits).")


def ci(row: dict | None) -> str:
    if row is None or row.get("mean") is None:
        return "-"
    mean = row["mean"]
    if row.get("ci_low") is None:
        return f"{mean:,.1f}"
    return f"{mean:,.1f} [{row['ci_low']:,.1f}, {row['ci_high']:,.1f}]"


def interval(low: float, high: float) -> str:
    return "-" if math.isnan(high) else f"{low:.1f} to {high:.1f}"


def percent(value: float | None) -> str:
    return "-" if value is None else f"{value:.0%}"


def duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.2f} h"
