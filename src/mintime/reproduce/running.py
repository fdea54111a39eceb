"""Running a study's pieces: one task's sweep (through `mintime.sweep`, so a rerun resumes it)
and the final evaluation of each run's newest snapshot (through `mintime.evaluate`, in worker
processes, both ways (sampled and deterministic actions), each skipped where `evaluation.json`
already records it)."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mintime.errors import UserError
from mintime.reproduce.settings import FINAL_ACTIONS, Settings
from mintime.runtime import configure_torch


def sweep_task(settings: Settings, env: str, base: dict[str, Any], grid: dict[str, list[Any]]
           ) -> tuple[list[Path], list[str]]:
    """One task's sweep under OUT/runs/ENV: the finished run directories and the failures."""
    from mintime.sweep import run_sweep

    result = run_sweep({"base": {"env": env, **base}, "grid": grid},
                       settings.out / "runs" / env, backend=settings.backend,
                       workers=settings.workers, address=settings.address, quiet=settings.quiet,
                       batched=settings.batched, max_stack=settings.max_stack,
                       device=settings.device)
    if result.stopped_by is not None:
        raise KeyboardInterrupt(result.stopped_by)
    done = [r.run_dir for r in result.runs if r.status in ("done", "resumed", "skipped")]
    failures = [f"{env}/{r.name}: {r.status}" + (f" ({r.error})" if r.error else "")
                for r in result.runs if r.run_dir not in done]
    return done, failures


def final_evaluation(settings: Settings, runs: Sequence[Path]) -> list[str]:
    """Steps to goal / on goal of each run's final policy, both ways (`FINAL_ACTIONS`: sampled
    as the paper's code, and deterministic), `workers` runs at a time in their own processes;
    an evaluation that its evaluation.json already records with this protocol for the newest
    snapshot is not repeated (a rerun resumes). Returns the runs that could not be evaluated."""
    import concurrent.futures
    import multiprocessing

    from mintime.evaluate import evaluation_record
    from mintime.rundir import RunDir

    protocol = {"episodes": settings.final_episodes, "episode_steps": settings.final_steps,
                "seed": 0}
    todo = []
    for run in runs:
        newest = RunDir.open(run).snapshot_steps()[-1]
        record = evaluation_record(run)
        missing = [a for a in FINAL_ACTIONS
                   if record.get(a) != {**protocol, "snapshots": [newest]}]
        if missing:
            todo.append((run, newest, missing))
    if not todo:
        return []
    if not settings.quiet:
        print(f"evaluating {len(todo)} final policies: {settings.final_episodes} episodes x "
              f"{settings.final_steps:,} steps each, actions {' and '.join(FINAL_ACTIONS)}",
              file=sys.stderr)
    failures = []
    workers = min(settings.workers or os.cpu_count() or 1, len(todo))
    with concurrent.futures.ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        jobs = {pool.submit(_evaluate_one, run, newest, protocol, missing): run
                for run, newest, missing in todo}
        for job in concurrent.futures.as_completed(jobs):
            try:
                job.result()
            except (UserError, OSError) as error:
                failures.append(f"{jobs[job].name}: final evaluation failed ({error})")
    return failures


def _evaluate_one(run: Path, snapshot: int, protocol: dict[str, int],
                  actions: Sequence[str]) -> None:
    """One run's final evaluations in a worker process, one after another (they share its
    evaluation.csv): physics and actor on one thread each."""
    from mintime.evaluate import write_evaluation

    configure_torch(1)
    for how in actions:
        write_evaluation(run, [snapshot], protocol["episodes"], protocol["episode_steps"],
                         seed=protocol["seed"], threads=1, echo=False, actions=how)


def by_field(runs: Sequence[Path], field: str) -> dict[str, list[Path]]:
    from mintime.plots import group_runs

    return group_runs(list(runs), field)
