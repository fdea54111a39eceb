"""`mintime reproduce`: the paper's simulation studies, one command each.

    mintime reproduce formulations|timeouts|hits [--scale 0.1] [--seeds N]
                      [--backend local|ray] [--workers N] [--address ADDR] --out reports/NAME

- formulations (Sec. 4): SAC with the guiding, contact and minimum-time formulations on
  reacher-easy and reacher-hard. Learning curves; the final policies' steps to goal and steps on
  goal (500 episodes x 5000 steps each); the cross-formulation curves (every policy scored on
  every formulation's task during training).
- timeouts (Sec. 5): minimum-time learning curves for several time limits on ball-in-cup,
  reacher-easy and reacher-hard, with 20,000 warm-up steps (Appendix A.1), beside the initial
  policy's target hits for the same time limits.
- hits (Sec. 5): the hit histograms of the three tasks.

Each study trains through `mintime.sweep` (one sweep per task under `OUT/runs/ENV/`, so a rerun
of the same command resumes it: finished runs are skipped, interrupted ones resumed), evaluates
through `mintime.evaluate`, counts hits through `mintime.hits`, draws through `mintime.plots`
(figures in `OUT/figures/`, each with its numbers in a CSV beside it) and writes `OUT/report.md`
with the tables: numbers, seeds, steps, wall time, and which defaults are the paper's and which
are mintime's.

Where the paper gives sizes they are the defaults: 30 seeds; Sec. 5's budgets (200K steps
Reacher-Easy, 500K Reacher-Hard, 300K Ball-in-Cup), time limits 50, 100, 500, 1000, 5000 and the
goal without the velocity condition, as the paper's code ran it; Sec. 4's 500 x 5000-step
evaluation and its cross-formulation evaluation every 10K steps. Where it gives none, the
choices are mintime's and the report says so: Sec. 4's budgets (Sec. 5's), its minimum-time
time limit and reset penalty (1000 and 20, the paper's example penalty), its velocity condition
(mintime's min-time default for the reacher, Table 1's "near-zero velocity").

`--scale` multiplies the training budgets (and the Sec. 5 warm-up, at least 1000) for a quick
look; the evaluation and the hit protocol keep their sizes.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mintime.errors import UserError
from mintime.runtime import configure_torch
from mintime.values import number, parse_integer

STUDIES = ("formulations", "timeouts", "hits")
#: The paper's runs per curve (Secs. 4 and 5).
SEEDS = 30
#: Sec. 5's budgets, as the paper's code ran them (used for Sec. 4 as well: mintime's choice).
BUDGETS = {"reacher-easy": 200_000, "reacher-hard": 500_000, "ball-in-cup": 300_000}
FORMULATION_ENVS = ("reacher-easy", "reacher-hard")
FORMULATIONS = ("guiding", "contact", "min-time")
#: Sec. 4 scores the policies on the other formulations' tasks every 10K steps.
EVAL_EVERY = 10_000
EVAL_EPISODES = 10
#: Sec. 4: "500 episodes, lasting 5K timesteps each".
FINAL_EPISODES = 500
FINAL_STEPS = 5000
TIMEOUT_ENVS = ("ball-in-cup", "reacher-easy", "reacher-hard")
#: The paper's code for Sec. 5's learning curves.
TIMEOUT_TIME_LIMITS = (50, 100, 500, 1000, 5000)
#: Appendix A.1: "for experiments in Sec. 5, the warm-up time steps is set to 20000".
TIMEOUT_WARMUP = 20_000
HIT_ENVS = TIMEOUT_ENVS


@dataclass
class Settings:
    study: str
    out: Path
    scale: float = 1.0
    seeds: int = SEEDS
    envs: tuple[str, ...] | None = None  # None: the study's
    time_limits: tuple[int, ...] | None = None  # timeouts / hits; None: the study's
    final_episodes: int = FINAL_EPISODES
    final_steps: int = FINAL_STEPS
    backend: str = "local"
    workers: int | None = None
    address: str | None = None
    quiet: bool = False
    command: str = ""


@dataclass
class Section:
    """Part of a report: a title, markdown lines, and whether every run in it finished."""

    title: str
    lines: list[str]
    failures: list[str]


# -- sizes ------------------------------------------------------------------------------------
def scaled(steps: int, scale: float, floor: int = 1000) -> int:
    """A step budget times `scale`, in whole hundreds, at least `floor`."""
    return max(floor, round(steps * scale / 100) * 100)


def eval_every(steps: int) -> int:
    """Sec. 4's every 10K steps; a scaled-down budget still gets about 20 points per curve."""
    return min(EVAL_EVERY, max(1000, steps // 20))


def _velocity_free(env: str) -> dict[str, Any]:
    """Sec. 5's goal: no velocity condition (reacher); ball-in-cup has none to drop."""
    from mintime.registry import get_spec

    return {"velocity_tolerance": None} if "velocity_tolerance" in get_spec(env).options else {}


# -- running -----------------------------------------------------------------------------------
def _sweep(settings: Settings, env: str, base: dict[str, Any], grid: dict[str, list[Any]]
           ) -> tuple[list[Path], list[str]]:
    """One task's sweep under OUT/runs/ENV: the finished run directories and the failures."""
    from mintime.sweep import run_sweep

    result = run_sweep({"base": {"env": env, **base}, "grid": grid},
                       settings.out / "runs" / env, backend=settings.backend,
                       workers=settings.workers, address=settings.address, quiet=settings.quiet)
    if result.stopped_by is not None:
        raise KeyboardInterrupt(result.stopped_by)
    done = [r.run_dir for r in result.runs if r.status in ("done", "resumed", "skipped")]
    failures = [f"{env}/{r.name}: {r.status}" + (f" ({r.error})" if r.error else "")
                for r in result.runs if r.run_dir not in done]
    return done, failures


def _final_evaluation(settings: Settings, runs: Sequence[Path]) -> list[str]:
    """Steps to goal / on goal of each run's final policy, `workers` runs at a time in their
    own processes, unless its evaluation.json already records this protocol for its newest
    snapshot (a rerun resumes). Returns the runs that could not be evaluated."""
    import concurrent.futures
    import json
    import multiprocessing

    from mintime.rundir import RunDir

    protocol = {"episodes": settings.final_episodes, "episode_steps": settings.final_steps,
                "seed": 0}
    todo = []
    for run in runs:
        newest = RunDir.open(run).snapshot_steps()[-1]
        record = run / "evaluation.json"
        if record.is_file() and (run / "evaluation.csv").is_file():
            with contextlib.suppress(ValueError):
                if json.loads(record.read_text()) == {**protocol, "snapshots": [newest]}:
                    continue
        todo.append((run, newest))
    if not todo:
        return []
    if not settings.quiet:
        print(f"evaluating {len(todo)} final policies: {settings.final_episodes} episodes x "
              f"{settings.final_steps:,} steps each", file=sys.stderr)
    failures = []
    workers = min(settings.workers or os.cpu_count() or 1, len(todo))
    with concurrent.futures.ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        jobs = {pool.submit(_evaluate_one, run, newest, protocol): run for run, newest in todo}
        for job in concurrent.futures.as_completed(jobs):
            try:
                job.result()
            except (UserError, OSError) as error:
                failures.append(f"{jobs[job].name}: final evaluation failed ({error})")
    return failures


def _evaluate_one(run: Path, snapshot: int, protocol: dict[str, int]) -> None:
    """One final evaluation in a worker process: physics and actor on one thread each."""
    from mintime.evaluate import write_evaluation

    configure_torch(1)
    write_evaluation(run, [snapshot], protocol["episodes"], protocol["episode_steps"],
                     seed=protocol["seed"], threads=1, echo=False)


def _by(runs: Sequence[Path], field: str) -> dict[str, list[Path]]:
    from mintime.plots import group_runs

    return group_runs(list(runs), field)


# -- the studies ------------------------------------------------------------------------------
def formulations_study(settings: Settings) -> list[Section]:
    from mintime import plots

    envs = settings.envs or FORMULATION_ENVS
    figures = settings.out / "figures"
    sections, all_runs, failures = [], [], []
    sizes = ["| task | steps per run | runs (formulations x seeds) | cross-formulation "
             "evaluation | training time, summed over runs | this invocation |",
             "|---|---|---|---|---|---|"]
    for env in envs:
        start = time.perf_counter()
        steps = scaled(BUDGETS[env], settings.scale)
        every = eval_every(steps)
        base = {"steps": steps, "eval_every": every, "eval_episodes": EVAL_EPISODES,
                "save_every": max(every, steps // 4), "checkpoint_every": min(10_000, every)}
        runs, failed = _sweep(settings, env, base, {"formulation": list(FORMULATIONS),
                                                    "seed": list(range(settings.seeds))})
        failed += _final_evaluation(settings, runs)
        all_runs += runs
        failures += failed
        sizes.append(f"| {env} | {steps:,} | {len(FORMULATIONS)} x {settings.seeds} | "
                     f"every {every:,} steps, {EVAL_EPISODES} episodes per formulation | "
                     f"{_duration(_training_time(runs))} | "
                     f"{_duration(time.perf_counter() - start)} |")
    if not all_runs:
        return [Section("Formulations (Sec. 4)", ["No run finished."], failures)]

    lines = ["### Learning curves", ""]
    for formulation, runs in _by(all_runs, "formulation").items():
        name = f"learning-{formulation}.png"
        rows = _draw(lines, name, plots.curves, runs, "return", "env", figures / name,
                     title=f"{formulation} formulation: return per task episode")
        lines += _final_point_table(rows, "task", f"{formulation}: return at the last step")
    sections.append(Section("Formulations (Sec. 4): learning", [*sizes, "", *lines], []))

    lines = [f"Each run's final policy, deterministic, on {settings.final_episodes} episodes of "
             f"{settings.final_steps:,} steps that do not end at the goal (the in-target test, "
             "no velocity condition, for every formulation). Per-run means, then the mean "
             "across runs with a 95% bootstrap CI. The paper: minimum-time policies reach the "
             "goal ~3x faster than guiding ones on Reacher-Easy and ~2x on Reacher-Hard, and "
             "stay on it over 500 steps longer.", "",
             "| task | formulation | runs | steps to goal | never reached | steps on goal |",
             "|---|---|---|---|---|---|"]
    ratios, pictures = [], []
    for env, runs in _by(all_runs, "env").items():
        name = f"steps-to-goal-{env}.png"
        rows = _draw(pictures, name, plots.evaluation_bars, runs, "formulation",
                     figures / name, title=f"{env}: final policies")
        cell = {(r["group"], r["x"]): r for r in rows}
        for formulation in FORMULATIONS:
            if (formulation, "steps_on_goal") not in cell:
                continue
            to_goal, on_goal = cell[(formulation, "steps_to_goal")], cell[(formulation,
                                                                          "steps_on_goal")]
            never = cell[(formulation, "never_reached_fraction")]
            lines.append(f"| {env} | {formulation} | {on_goal['n']} | {_ci(to_goal)} | "
                         f"{_percent(never['mean'])} | {_ci(on_goal)} |")
        ratios.append(_ratio_line(env, cell))
    lines += ["", *ratios, "", *pictures]
    sections.append(Section("Formulations (Sec. 4): final learned behaviour", lines, []))

    lines = ["Every policy scored during training on each formulation's task: guiding and "
             "contact returns over 1000 steps, minimum-time returns with the run's time limit "
             "and reset penalty (else 1000 and 20), episodes cut at 5,000 steps. Mean return at "
             "the last evaluation, across runs (95% bootstrap CI).", "",
             "| task | scored on | " + " | ".join(f"trained {f}" for f in FORMULATIONS) + " |",
             "|---|---|" + "---|" * len(FORMULATIONS)]
    notes: list[str] = []
    for env, runs in _by(all_runs, "env").items():
        for scored in FORMULATIONS:
            name = f"eval-{scored}-{env}.png"
            rows = _draw(notes, name, plots.curves, runs, f"eval-{scored}", "formulation",
                         figures / name, title=f"{env}: return on the {scored} task")
            last = _last_points(rows)
            cells = [_ci(last[f]) if f in last else "-" for f in FORMULATIONS]
            lines.append(f"| {env} | [{scored}](figures/{name}) | " + " | ".join(cells) + " |")
    lines += ["", *[n for n in notes if n.startswith("- ")]]
    sections.append(Section("Formulations (Sec. 4): cross-formulation evaluation", lines,
                            failures))
    return sections


def timeouts_study(settings: Settings) -> list[Section]:
    from mintime import hits, plots

    envs = settings.envs or TIMEOUT_ENVS
    time_limits = settings.time_limits or TIMEOUT_TIME_LIMITS
    warmup = scaled(TIMEOUT_WARMUP, settings.scale)
    figures = settings.out / "figures"
    lines = [f"Minimum-time SAC, time limits {', '.join(map(str, time_limits))}, reset penalty "
             f"20, {warmup:,} warm-up steps, the goal without the velocity condition; the "
             f"initial policy's target hits in 20K steps for the same time limits "
             f"({settings.seeds} seeds). Return at the last step: the mean across runs, 95% "
             "bootstrap CI. The paper: final performance follows the hit count.", "",
             "| task | steps per run | time limit | mean target hits (95% CI) | return at the "
             "last step | runs |", "|---|---|---|---|---|---|"]
    failures, hit_files, notes, pictures = [], [], [], []
    for env in envs:
        start = time.perf_counter()
        steps = scaled(BUDGETS[env], settings.scale)
        env_kwargs = _velocity_free(env)
        result = hits.count_hits(env, time_limits, list(range(settings.seeds)),
                                 env_kwargs=env_kwargs)
        hits.write_outputs(result, hits.recommend(result), settings.out / "hits" / env)
        hit_files.append(settings.out / "hits" / env / "hits.csv")
        base = {"formulation": "min-time", "steps": steps, "warmup": warmup,
                "env_kwargs": env_kwargs, "checkpoint_every": min(10_000, max(1000, steps // 10)),
                "save_every": max(1000, steps // 4)}
        runs, failed = _sweep(settings, env, base, {"time_limit": list(time_limits),
                                                    "seed": list(range(settings.seeds))})
        failures += failed
        last: dict[str, dict] = {}
        if runs:
            name = f"learning-{env}.png"
            rows = _draw(pictures, name, plots.curves, runs, "return", "time_limit",
                         figures / name, title=f"{env}: minimum-time return by time limit")
            last = _last_points(rows)
        low, high = result.ci95()
        for t, mean_hits, lo, hi in zip(time_limits, result.mean(), low, high, strict=True):
            point = last.get(str(t))
            lines.append(f"| {env} | {steps:,} | {t} | {mean_hits:.1f} ({_range(lo, hi)}) | "
                         f"{_ci(point) if point else '-'} | {point['n'] if point else 0} |")
        notes.append(_hits_vs_return(env, time_limits, result.mean(), last,
                                     time.perf_counter() - start))
    _draw(pictures, "hits.png", plots.hits_histogram, hit_files, figures / "hits.png",
          title="initial-policy target hits in 20K steps")
    lines += ["", *notes, "", *pictures]
    return [Section("Time limits (Sec. 5)", lines, failures)]


def hits_study(settings: Settings) -> list[Section]:
    from mintime import hits, plots

    envs = settings.envs or HIT_ENVS
    time_limits = settings.time_limits or hits.DEFAULT_TIME_LIMITS
    figures = settings.out / "figures"
    lines = [f"The initial policy (SAC's, tanh of N(0, I)) for 20K steps per seed, "
             f"{settings.seeds} seeds, reset penalty 20, the goal without the velocity "
             "condition (Sec. 5's code). Mean target hits with a 95% CI (Student's t over "
             "seeds); Sec. 6's bar: 10 hits per 20K steps.", "",
             "| task | " + " | ".join(f"T={t}" for t in time_limits) + " | recommended |",
             "|---|" + "---|" * (len(time_limits) + 1)]
    hit_files = []
    for env in envs:
        result = hits.count_hits(env, time_limits, list(range(settings.seeds)),
                                 env_kwargs=_velocity_free(env))
        recommendation = hits.recommend(result)
        hits.write_outputs(result, recommendation, settings.out / "hits" / env)
        hit_files.append(settings.out / "hits" / env / "hits.csv")
        verdict = (f"{recommendation.time_limit}" if recommendation.meets_threshold
                   else f"none meets the bar (best {recommendation.time_limit})")
        lines.append(f"| {env} | " + " | ".join(f"{m:.1f}" for m in result.mean())
                     + f" | {verdict} |")
    figure: list[str] = []
    _draw(figure, "hits.png", plots.hits_histogram, hit_files, figures / "hits.png",
          title="initial-policy target hits in 20K steps")
    lines += ["", *figure]
    return [Section("Target hits (Sec. 5)", lines, [])]


STUDY_FUNCTIONS = {"formulations": formulations_study, "timeouts": timeouts_study,
                   "hits": hits_study}


def reproduce(settings: Settings) -> int:
    """Run a study and write OUT/report.md. 0: every run finished; 1: some failed."""
    from mintime.rundir import atomic_write_text

    settings.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    sections = STUDY_FUNCTIONS[settings.study](settings)
    wall = time.perf_counter() - start
    failures = [f for s in sections for f in s.failures]
    report = _report(settings, sections, failures, wall)
    atomic_write_text(settings.out / "report.md", report)
    print(f"wrote {settings.out / 'report.md'} ({_duration(wall)})")
    for failure in failures:
        print(f"failed: {failure}", file=sys.stderr)
    return 1 if failures else 0


# -- the report ---------------------------------------------------------------------------------
def _report(settings: Settings, sections: list[Section], failures: list[str],
            wall: float) -> str:
    import mintime

    lines = [f"# mintime reproduce {settings.study}", "",
             f"`{settings.command}`", "",
             f"mintime {mintime.__version__}, {time.strftime('%Y-%m-%d %H:%M %Z')}, "
             f"{platform.node() or 'this machine'} ({os.cpu_count()} CPU cores), "
             f"backend {settings.backend}, workers {settings.workers or 'all cores'}; "
             f"this invocation took {_duration(wall)} (runs finished by an earlier invocation "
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


def _draw(lines: list[str], name: str, plot: Any, *args: Any, **kwargs: Any) -> list[dict]:
    """Draw one figure and link it in `lines`; when its inputs cannot make it (at a small scale
    a run may finish no task episode), say so in `lines` instead. Its rows, or []."""
    runs = args[0]
    if plot is not _hits_plot() and args[1:2] in (("return",),):
        runs, left_out = _with_episodes(runs)
        if left_out:
            lines.append(f"- {name}: {len(left_out)} of {len(args[0])} runs finished no task "
                         f"episode and are not in the curve: "
                         f"{', '.join(r.name for r in left_out)}")
        if not runs:
            return []
        args = (runs, *args[1:])
    try:
        rows = plot(*args, **kwargs)
    except UserError as error:
        lines.append(f"- {name}: not drawn ({error})")
        return []
    lines += [f"![{name}](figures/{name})", ""]
    return rows


def _hits_plot() -> Any:
    from mintime.plots import hits_histogram

    return hits_histogram


def _with_episodes(runs: Sequence[Path]) -> tuple[list[Path], list[Path]]:
    """The runs whose episodes.csv holds a finished task episode, and the others."""
    from mintime.rundir import read_csv

    kept, left_out = [], []
    for run in runs:
        (kept if read_csv(run / "episodes.csv") else left_out).append(run)
    return kept, left_out


def _training_time(runs: Sequence[Path]) -> float:
    """Seconds of training of finished runs (their summary.json's wall_time), summed."""
    import json

    return sum(json.loads((run / "summary.json").read_text())["wall_time"] for run in runs
               if (run / "summary.json").is_file())


def _last_points(rows: list[dict]) -> dict[str, dict]:
    """The last grid point of each group's curve."""
    last: dict[str, dict] = {}
    for row in rows:
        if row["group"] not in last or row["x"] >= last[row["group"]]["x"]:
            last[row["group"]] = row
    return last


def _final_point_table(rows: list[dict], what: str, title: str) -> list[str]:
    out = [f"| {what} | step | runs | {title} |", "|---|---|---|---|"]
    for group, row in _last_points(rows).items():
        out.append(f"| {group} | {row['x']:,} | {row['n']} | {_ci(row)} |")
    return [*out, ""]


def _ratio_line(env: str, cell: dict[tuple[str, str], dict]) -> str:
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


def _hits_vs_return(env: str, time_limits: Sequence[int], mean_hits: np.ndarray,
                    last: dict[str, dict], wall: float) -> str:
    from scipy import stats

    pairs = [(h, last[str(t)]["mean"]) for t, h in zip(time_limits, mean_hits, strict=True)
             if str(t) in last and last[str(t)]["mean"] is not None]
    text = f"- {env} ({_duration(wall)}): "
    if len(pairs) < 3 or len({p[0] for p in pairs}) < 2 or len({p[1] for p in pairs}) < 2:
        return text + "too few distinct time limits for a rank correlation."
    rho = stats.spearmanr([p[0] for p in pairs], [p[1] for p in pairs]).statistic
    return (text + f"Spearman rank correlation between mean target hits and the final return "
            f"across time limits: {rho:+.2f} ({len(pairs)} time limits).")


def _ci(row: dict | None) -> str:
    if row is None or row.get("mean") is None:
        return "-"
    mean = row["mean"]
    if row.get("ci_low") is None:
        return f"{mean:,.1f}"
    return f"{mean:,.1f} [{row['ci_low']:,.1f}, {row['ci_high']:,.1f}]"


def _range(low: float, high: float) -> str:
    return "-" if math.isnan(high) else f"{low:.1f} to {high:.1f}"


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{value:.0%}"


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.2f} h"


# -- the command --------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("study", choices=STUDIES)
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="where the runs, figures and report.md go (a rerun resumes)")
    parser.add_argument("--scale", default="1", help="multiply the step budgets (quick look)")
    parser.add_argument("--seeds", default=str(SEEDS), help="runs per curve")
    parser.add_argument("--envs", help="a comma-separated subset of the study's tasks")
    parser.add_argument("--time-limits", help="timeouts / hits: comma-separated time limits")
    parser.add_argument("--final-episodes", default=str(FINAL_EPISODES),
                        help="formulations: episodes per final policy")
    parser.add_argument("--final-steps", default=str(FINAL_STEPS),
                        help="formulations: steps per final-evaluation episode")
    parser.add_argument("--backend", default="local", choices=("local", "ray"))
    parser.add_argument("--workers", help="runs at once (default: all cores)")
    parser.add_argument("--address", help="a Ray cluster (--backend ray): auto or HOST:PORT")
    parser.add_argument("--quiet", action="store_true")


def command(args: argparse.Namespace) -> int:
    settings = Settings(
        study=args.study, out=Path(args.out), scale=number("--scale", args.scale),
        seeds=parse_integer("--seeds", args.seeds, 1),
        envs=_envs(args.envs, args.study) if args.envs else None,
        time_limits=(tuple(parse_integer("--time-limits", t, 1)
                           for t in args.time_limits.split(",")) if args.time_limits else None),
        final_episodes=parse_integer("--final-episodes", args.final_episodes, 1),
        final_steps=parse_integer("--final-steps", args.final_steps, 1),
        backend=args.backend, workers=parse_integer("--workers", args.workers, 1)
        if args.workers else None, address=args.address, quiet=args.quiet,
        command=_command_line(args))
    if args.time_limits and args.study == "formulations":
        raise UserError("--time-limits is for the timeouts and hits studies")
    if settings.out.exists() and not settings.out.is_dir():
        raise UserError(f"--out {settings.out} exists and is not a directory")
    try:
        return reproduce(settings)
    except KeyboardInterrupt:
        print(f"stopped; rerun the same command to continue ({settings.out})", file=sys.stderr)
        return 130


def _command_line(args: argparse.Namespace) -> str:
    """The command as typed, from the parsed flags (defaults left out)."""
    parts = ["mintime reproduce", args.study]
    for flag in ("scale", "seeds", "envs", "time_limits", "final_episodes", "final_steps",
                 "backend", "workers", "address"):
        value = getattr(args, flag)
        default = {"scale": "1", "seeds": str(SEEDS), "final_episodes": str(FINAL_EPISODES),
                   "final_steps": str(FINAL_STEPS), "backend": "local"}.get(flag)
        if value is not None and value != default:
            parts.append(f"--{flag.replace('_', '-')} {value}")
    return " ".join([*parts, "--out", args.out])


def _envs(text: str, study: str) -> tuple[str, ...]:
    valid = {"formulations": FORMULATION_ENVS, "timeouts": TIMEOUT_ENVS, "hits": HIT_ENVS}[study]
    envs = tuple(e.strip() for e in text.split(",") if e.strip())
    unknown = [e for e in envs if e not in valid]
    if unknown or not envs:
        raise UserError(f"--envs: {', '.join(unknown) or text!r} not in the {study} study's "
                        f"tasks ({', '.join(valid)})")
    return envs
