"""The sweep's scheduler: which runs to train, skip or resume, keeping `workers` of them going
on a backend, stopping them on SIGINT / SIGTERM, and the sweep directory's files.

The sweep directory (`--out`) is written only here and by the runs themselves::

    DIR/sweep.yaml          the spec, as given (a rerun with a different spec is refused)
    DIR/sweep.csv           name, status, wall_time, error of every run (rewritten atomically)
    DIR/runs/NAME/          normal run directories (`mintime train`'s), summary.json when done
    DIR/logs/NAME.log       each run's stdout and stderr, appended per attempt
    DIR/errors/NAME.txt     the traceback of a run that failed (removed once it succeeds)

A rerun of the same sweep resumes it: runs with `summary.json` are skipped untouched, runs with
a run directory are resumed from their newest checkpoint, the rest start.
"""

from __future__ import annotations

import signal
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mintime.errors import UserError
from mintime.files import atomic_write_text, read_csv, write_csv
from mintime.runtime import stop_signals
from mintime.sweep.backends import BACKENDS, Backend, make_backend
from mintime.sweep.spec import SweepRun, SweepSpec, as_spec, expand, load_sweep
from mintime.sweep.worker import run_state, trainer

#: What happened to a run in this invocation of the sweep.
#: done: trained to the end; resumed: continued from a checkpoint to the end; skipped: already
#: done before; failed: raised (see errors/NAME.txt) or its process died; interrupted: stopped
#: by a signal, checkpointed, resumable; pending: never started (the sweep was stopped first).
STATUSES = ("done", "resumed", "skipped", "failed", "interrupted", "pending", "running")
FINISHED = ("done", "resumed", "skipped")
INDEX_COLUMNS = ("name", "status", "wall_time", "error")


@dataclass
class RunResult:
    name: str
    run_dir: Path
    status: str
    error: str | None = None
    #: Seconds this sweep spent on the run (None: it did not run this time).
    wall_time: float | None = None


@dataclass
class SweepResult:
    out: Path
    runs: list[RunResult]
    #: The signal that stopped the sweep (SIGINT, SIGTERM), or None when it ran to the end.
    stopped_by: str | None = None

    def counts(self) -> dict[str, int]:
        return {s: n for s in STATUSES if (n := sum(r.status == s for r in self.runs))}

    @property
    def failed(self) -> list[RunResult]:
        return [r for r in self.runs if r.status == "failed"]

    def exit_status(self) -> int:
        """0: every run is done; 1: some run failed; 128 + signal: the sweep was stopped."""
        if self.stopped_by is not None:
            return 128 + signal.Signals[self.stopped_by].value
        return 1 if any(r.status not in FINISHED for r in self.runs) else 0


def run_sweep(spec: SweepSpec | Mapping[str, Any], out: str | Path, backend: str = "local",
              workers: int | None = None, address: str | None = None,
              quiet: bool = False) -> SweepResult:
    """Run (or continue) every run of `spec` under `out`; see the module docstring.

    `workers`: runs at once (default: this machine's cores; with a Ray `address`, the
    cluster's CPUs). SIGINT / SIGTERM stop the runs, which checkpoint; a rerun continues.
    User errors (a bad spec, an `out` holding something else, no Ray) raise UserError before
    anything is written.
    """
    spec = as_spec(spec)
    if backend not in BACKENDS:
        raise UserError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 1):
        raise UserError(f"workers must be a positive integer, got {workers!r}")
    if address is not None and backend != "ray":
        raise UserError("an address is for the ray backend (--backend ray)")
    runs = expand(spec)
    _check_tasks(runs)
    out = Path(out).absolute()  # Ray workers elsewhere need the full (shared) path
    exists = _check_sweep_dir(out, runs)
    results, todo = _plan(runs, out)
    ordered = list(results.values())

    pool = None
    progress = None
    stopped_by = None
    try:
        if todo:  # Ray starts (or is found missing) before anything is written
            pool = make_backend(backend, workers, address)
        _create_sweep_dir(out, spec, exists)
        for r in ordered:
            if r.status in ("skipped", "failed"):
                _record_error(out, r, None)
        _write_index(out, ordered)
        progress = _SweepProgress(ordered, quiet)
        skipped = sum(r.status == "skipped" for r in ordered)
        progress.say(f"sweep {out}: {plural(len(runs), 'run')}, {skipped} done before, "
                     f"{len(todo)} to run"
                     + (f" on {plural(pool.limit, backend + ' worker')}" if pool else ""))
        if pool is not None:
            stopped_by = _schedule(pool, todo, results, out, progress)
    finally:
        if pool is not None:
            pool.close()
        if progress is not None:
            progress.close()
    _write_index(out, ordered)
    return SweepResult(out=out, runs=ordered, stopped_by=stopped_by)


def _plan(runs: list[SweepRun], out: Path) -> tuple[dict[str, RunResult], deque]:
    """Each run's result so far (skipped when done before, failed when its directory holds
    something else, else pending) and the tasks of the pending ones, in order."""
    results = {r.name: RunResult(r.name, out / "runs" / r.name, "pending") for r in runs}
    todo: deque = deque()
    for run in runs:
        result = results[run.name]
        try:
            state = run_state(result.run_dir, run.config)
        except UserError as error:
            result.status, result.error = "failed", str(error)
            continue
        if state == "done":
            result.status = "skipped"
        else:
            todo.append({"name": run.name, "run_dir": str(result.run_dir),
                         "log": str(out / "logs" / f"{run.name}.log"),
                         "config": run.config.to_dict()})
    return results, todo


def _schedule(pool: Backend, todo: deque, results: dict[str, RunResult],
              out: Path, progress: _SweepProgress) -> str | None:
    """Keep `pool.limit` runs going until all are done or a signal stops the sweep.

    The first SIGINT / SIGTERM stops the running runs gently (they checkpoint); a second
    kills them. Returns the name of the signal that stopped the sweep, or None.
    """
    signals: list[int] = []
    started: dict[str, float] = {}
    stops = 0
    with stop_signals(signals.append):
        while todo or started:
            if len(signals) > stops:
                stops = len(signals)
                todo.clear()  # never started: they stay pending
                pool.stop(force=stops > 1)
                progress.say(f"{signal.Signals(signals[0]).name}: stopping "
                             f"{plural(len(started), 'running run')} (they checkpoint; rerun "
                             f"the sweep to continue)"
                             + ("" if stops > 1 else "; again to kill them"))
            while todo and len(started) < pool.limit:
                task = todo.popleft()
                pool.start(task)
                started[task["name"]] = time.monotonic()
                results[task["name"]].status = "running"
            for name, outcome in pool.wait(timeout=0.25):
                run = results[name]
                run.wall_time = time.monotonic() - started.pop(name)
                if signals and (outcome is None or outcome.get("died")):
                    outcome = {"status": "interrupted", "error": None}  # we stopped it
                elif outcome is None:
                    outcome = {"status": "failed", "error": "cancelled", "traceback": None}
                run.status, run.error = outcome["status"], outcome["error"]
                _record_error(out, run, outcome.get("traceback"))
                _write_index(out, list(results.values()))
                progress.finished(run)
            progress.update()
    return signal.Signals(signals[0]).name if signals else None


def _record_error(out: Path, run: RunResult, trace: str | None) -> None:
    """errors/NAME.txt holds a failed run's traceback; a finished run has none."""
    path = out / "errors" / f"{run.name}.txt"
    if run.status == "failed":
        atomic_write_text(path, (trace or run.error or "") + "\n")
    elif run.status in FINISHED:
        path.unlink(missing_ok=True)


def _check_tasks(runs: list[SweepRun]) -> None:
    """Unknown envs, formulations or env options are user errors, found before any file is
    written (each distinct task is built once)."""
    seen = set()
    for run in runs:
        c = run.config
        key = (c.env, c.formulation, repr(sorted(c.env_options().items())))
        if key not in seen:
            seen.add(key)
            try:
                trainer().check_task(c)
            except UserError as error:  # mintime.make's messages
                raise UserError(f"run {run.name}: {error}") from None


def _check_sweep_dir(out: Path, runs: list[SweepRun]) -> bool:
    """Refuse a directory that holds anything but this sweep. True when it already holds it."""
    if not out.exists():
        return False
    if not out.is_dir():
        raise UserError(f"--out {out} is not a directory")
    spec_file = out / "sweep.yaml"
    if not spec_file.is_file():
        if any(out.iterdir()):
            raise UserError(f"--out {out} exists and is not a sweep directory (no sweep.yaml); "
                            f"choose another --out")
        return False
    try:
        previous = expand(load_sweep(spec_file))
    except UserError as error:
        raise UserError(f"--out {out} holds an unreadable sweep ({error})") from None
    same = [(r.name, r.config) for r in previous] == [(r.name, r.config) for r in runs]
    if not same:
        raise UserError(f"--out {out} holds a different sweep ({spec_file}); choose another "
                        f"--out to run this one")
    return True


def _create_sweep_dir(out: Path, spec: SweepSpec, exists: bool) -> None:
    try:
        for sub in ("runs", "logs", "errors"):
            (out / sub).mkdir(parents=True, exist_ok=True)
        if not exists:
            atomic_write_text(out / "sweep.yaml", spec.to_yaml())
    except OSError as error:
        raise UserError(f"cannot create sweep directory {out}: {error.strerror}") from None


def _write_index(out: Path, results: list[RunResult]) -> None:
    """DIR/sweep.csv: one row per run, wall time in tenths of a second."""
    write_csv(out / "sweep.csv", INDEX_COLUMNS,
              ({"name": r.name, "status": r.status, "error": r.error,
                "wall_time": None if r.wall_time is None else f"{r.wall_time:.1f}"}
               for r in results))


def read_index(out: str | Path) -> list[dict[str, str]]:
    """The rows of DIR/sweep.csv (name, status, wall_time, error)."""
    return read_csv(Path(out) / "sweep.csv")


class _SweepProgress:
    """On a terminal, a rich bar of finished runs with done / running / failed counts; a line
    per finished run in any case (plain on a pipe); nothing when quiet."""

    def __init__(self, runs: list[RunResult], quiet: bool) -> None:
        from rich.console import Console

        self.runs = runs
        self.quiet = quiet
        self._console = Console(stderr=True, highlight=False)
        self._progress = None
        if quiet or not self._console.is_terminal:
            return
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self._progress = Progress(
            TextColumn("[bold]runs[/] {task.completed:.0f}/{task.total:.0f}"), BarColumn(),
            TextColumn("{task.fields[text]}"), TimeElapsedColumn(),
            console=self._console, transient=False)
        self._task = self._progress.add_task("sweep", total=len(runs), text="")
        self.update()
        self._progress.start()

    def say(self, text: str) -> None:
        if not self.quiet:
            self._console.print(text, markup=False, soft_wrap=True)

    def finished(self, run: RunResult) -> None:
        wall = "" if run.wall_time is None else f" in {run.wall_time:.0f} s"
        error = f": {run.error}" if run.error else ""
        self.say(f"{run.name}: {run.status}{wall}{error}")

    def update(self) -> None:
        if self._progress is None:
            return
        counts = {s: sum(r.status == s for r in self.runs) for s in STATUSES}
        settled = sum(counts[s] for s in (*FINISHED, "failed", "interrupted"))
        text = (f"done {counts['done'] + counts['resumed']}  skipped {counts['skipped']}  "
                f"running {counts['running']}  failed {counts['failed']}  "
                f"pending {counts['pending']}")
        self._progress.update(self._task, completed=settled, text=text)

    def close(self) -> None:
        if self._progress is not None:
            self.update()
            self._progress.stop()


def plural(n: int, what: str) -> str:
    """`n` and `what`, plural unless n is 1: "1 run", "3 runs"."""
    return f"{n} {what}" + ("" if n == 1 else "s")

