"""The sweep's scheduler: which runs to train, skip or resume, keeping `workers` of them going
on a backend, stopping them on SIGINT / SIGTERM, and the sweep directory's files.

The sweep directory (`--out`) is written only here and by the runs themselves::

    DIR/sweep.yaml          the spec, as given (a rerun with a different spec is refused)
    DIR/sweep.csv           name, status, wall_time, error, stack of every run (rewritten
                            atomically)
    DIR/runs/NAME/          normal run directories (`mintime train`'s), summary.json when done
                            (and stack.json, for a member of a stacked group)
    DIR/logs/NAME.log       each run's (or stack's) stdout and stderr, appended per attempt
    DIR/errors/NAME.txt     the traceback of a run that failed (removed once it succeeds)

A rerun of the same sweep resumes it: runs with `summary.json` are skipped untouched, runs with
a run directory are resumed from their newest checkpoint, the rest start. With `batched`, the
runs that differ only in seed train as stacks (`stacking.plan_units`), each stack one unit of
work (one process, one Ray task); a stacked group resumes as a group.
"""

from __future__ import annotations

import json
import re
import signal
import sys
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mintime.errors import UserError
from mintime.files import atomic_write_text, read_csv, write_csv
from mintime.runtime import stop_signals
from mintime.sweep.backends import BACKENDS, Backend, make_backend
from mintime.sweep.spec import SweepRun, SweepSpec, as_spec, expand, load_sweep
from mintime.sweep.stacking import STACK_FILE, OnDisk, Unit, plan_units, seed_range
from mintime.sweep.worker import diverged, run_state, stack_group, stack_refusal, trainer

#: What happened to a run in this invocation of the sweep.
#: done: trained to the end; resumed: continued from a checkpoint to the end; skipped: already
#: done before; failed: raised (see errors/NAME.txt) or its process died; interrupted: stopped
#: by a signal, checkpointed, resumable; pending: never started (the sweep was stopped first).
STATUSES = ("done", "resumed", "skipped", "failed", "interrupted", "pending", "running")
FINISHED = ("done", "resumed", "skipped")
INDEX_COLUMNS = ("name", "status", "wall_time", "error", "stack")
#: What `--device` takes (the config's `device`).
DEVICE = re.compile(r"cpu|cuda(:\d+)?|auto")


@dataclass
class RunResult:
    name: str
    run_dir: Path
    status: str
    error: str | None = None
    #: Seconds this sweep spent on the run (None: it did not run this time).
    wall_time: float | None = None
    #: The stack it trained in this time (`--batched`), None when it trained alone.
    stack: str | None = None


@dataclass
class StackResult:
    """A stack of seeds that trained in this invocation, and what its stack.json says."""

    name: str
    seeds: tuple[int, ...]
    #: Its members' statuses this time, by name.
    statuses: dict[str, str]
    wall_time: float
    #: stack.json's throughput (env_steps_per_second, updates_per_second, wall_time), if any.
    throughput: dict[str, float] | None = None

    def describe(self) -> str:
        """`stack of 4 seeds (0-3): done in 812 s, 412 env steps/s`."""
        counts: dict[str, int] = {}
        for status in self.statuses.values():
            counts[status] = counts.get(status, 0) + 1
        how = next(iter(counts)) if len(counts) == 1 else ", ".join(
            f"{n} {s}" for s, n in counts.items())
        throughput = self.throughput or {}
        wall = throughput.get("wall_time") or self.wall_time
        line = (f"stack of {plural(len(self.seeds), 'seed')} ({seed_range(self.seeds)}): "
                f"{how} in {wall:,.0f} s")
        rate = throughput.get("env_steps_per_second")
        return line + (f", {rate:,.0f} env steps/s" if rate else "")


@dataclass
class SweepResult:
    out: Path
    runs: list[RunResult]
    #: The signal that stopped the sweep (SIGINT, SIGTERM), or None when it ran to the end.
    stopped_by: str | None = None
    #: The stacks of seeds trained this time (`--batched`), in the order they ended.
    stacks: list[StackResult] = field(default_factory=list)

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
              quiet: bool = False, batched: bool = False, max_stack: int | None = None,
              device: str | None = None) -> SweepResult:
    """Run (or continue) every run of `spec` under `out`; see the module docstring.

    `workers`: runs (with `batched`: stacks) at once (default: this machine's cores; with a
    Ray `address`, the cluster's CPUs). `batched`: runs that differ only in seed train as one
    stack, at most `max_stack` seeds each (default: all of a group). `device`: every run's
    config `device` (as if the spec's base set it). SIGINT / SIGTERM stop the runs, which
    checkpoint; a rerun continues. User errors (a bad spec, an `out` holding something else,
    no Ray) raise UserError before anything is written.
    """
    spec = as_spec(spec)
    if backend not in BACKENDS:
        raise UserError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 1):
        raise UserError(f"workers must be a positive integer, got {workers!r}")
    if address is not None and backend != "ray":
        raise UserError("an address is for the ray backend (--backend ray)")
    if max_stack is not None and (isinstance(max_stack, bool) or not isinstance(max_stack, int)
                                  or max_stack < 1):
        raise UserError(f"max-stack must be a positive integer, got {max_stack!r}")
    if max_stack is not None and not batched:
        raise UserError("--max-stack is for --batched sweeps")
    if device is not None:
        spec = _on_device(spec, device)
    runs = expand(spec)
    _check_tasks(runs)
    out = Path(out).absolute()  # Ray workers elsewhere need the full (shared) path
    exists = _check_sweep_dir(out, runs)
    results, units, warnings = _plan(runs, out, batched, max_stack)
    todo = deque(_task(unit, results, out) for unit in units)
    ordered = list(results.values())

    pool = None
    progress = None
    stopped_by = None
    stacks: list[StackResult] = []
    try:
        if todo:  # Ray starts (or is found missing) before anything is written
            gpus = any("members" in t and t["config"]["device"].startswith("cuda")
                       for t in todo)
            pool = make_backend(backend, workers, address, gpus=gpus)
        _create_sweep_dir(out, spec, exists)
        for r in ordered:
            if r.status in ("skipped", "failed"):
                _record_error(out, r, None)
        _write_index(out, ordered)
        for warning in warnings:  # not progress: printed even when quiet
            print(f"warning: {warning}", file=sys.stderr, flush=True)
        progress = _SweepProgress(ordered, quiet)
        skipped = sum(r.status == "skipped" for r in ordered)
        n_stacks = sum(unit.stacked for unit in units)
        to_run = sum(len(unit.runs) for unit in units)
        progress.say(f"sweep {out}: {plural(len(runs), 'run')}, {skipped} done before, "
                     f"{to_run} to run"
                     + (f" ({plural(n_stacks, 'stack')} of seeds)" if n_stacks else "")
                     + (f" on {plural(pool.limit, backend + ' worker')}" if pool else ""))
        if pool is not None:
            stopped_by = _schedule(pool, todo, results, out, progress, stacks)
    finally:
        if pool is not None:
            pool.close()
        if progress is not None:
            progress.close()
    _write_index(out, ordered)
    return SweepResult(out=out, runs=ordered, stopped_by=stopped_by, stacks=stacks)


def check_device(device: str | None) -> str | None:
    """`--device`'s value, checked (None: not given)."""
    if device is not None and (not isinstance(device, str) or not DEVICE.fullmatch(device)):
        raise UserError(f"--device must be cpu, cuda, cuda:N or auto, got {device!r}")
    return device


def _on_device(spec: SweepSpec, device: str) -> SweepSpec:
    """`--device`: the spec with every run's `device` set (in its base, so sweep.yaml keeps it)."""
    check_device(device)
    if "device" in spec.grid:
        raise UserError(f"--device {device}: {spec.source}'s grid sets device already")
    return as_spec(SweepSpec(base={**spec.base, "device": device}, grid=spec.grid,
                             source=spec.source))


def _plan(runs: list[SweepRun], out: Path, batched: bool, max_stack: int | None,
          ) -> tuple[dict[str, RunResult], list[Unit], list[str]]:
    """Each run's result so far (skipped when done before, failed when its directory holds
    something else or a seed of its stack diverged, else pending), the units that train the
    pending ones (`stacking.plan_units`), in order, and the warnings to print."""
    results = {r.name: RunResult(r.name, out / "runs" / r.name, "pending") for r in runs}
    disk: dict[str, OnDisk] = {}
    for run in runs:
        result = results[run.name]
        try:
            state = run_state(result.run_dir, run.config)
            disk[run.name] = OnDisk(state, stack_group(result.run_dir))
        except UserError as error:
            result.status, result.error = "failed", str(error)
            disk[run.name] = OnDisk("done")  # in no unit
            continue
        if state == "done":
            # A seed that diverged in its stack is finished (summary.json) but not done.
            message = diverged(result.run_dir)
            result.status, result.error = ("failed", message) if message else ("skipped", None)
    refusals: dict[Any, str | None] = {}

    def refusal(config: Any) -> str | None:  # once per task, as _check_tasks
        key = (config.mode, config.env, config.formulation,
               repr(sorted(config.env_options().items())))
        if key not in refusals:
            refusals[key] = stack_refusal(config)
        return refusals[key]

    units, warnings = plan_units(runs, disk, batched, max_stack, refusal)
    return results, units, warnings


def _task(unit: Unit, results: dict[str, RunResult], out: Path) -> dict[str, Any]:
    """What the worker gets (`worker.run_task`): one run, or a stack's members."""
    log = str(out / "logs" / f"{unit.name}.log")
    first = unit.runs[0]
    if not unit.stacked:
        return {"name": unit.name, "run_dir": str(results[first.name].run_dir), "log": log,
                "config": first.config.to_dict()}
    return {"name": unit.name, "log": log, "config": first.config.to_dict(),
            "members": [{"name": r.name, "run_dir": str(results[r.name].run_dir),
                         "seed": r.config.seed} for r in unit.runs]}


def _schedule(pool: Backend, todo: deque, results: dict[str, RunResult],
              out: Path, progress: _SweepProgress, stacks: list[StackResult]) -> str | None:
    """Keep `pool.limit` units (runs or stacks) going until all are done or a signal stops
    the sweep; each ended stack is appended to `stacks`.

    The first SIGINT / SIGTERM stops the running runs gently (they checkpoint); a second
    kills them. Returns the name of the signal that stopped the sweep, or None.
    """
    signals: list[int] = []
    started: dict[str, float] = {}
    tasks: dict[str, dict[str, Any]] = {}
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
                tasks[task["name"]] = task
                for name in _members(task):
                    if results[name].status == "pending":  # not a finished member of a stack
                        results[name].status = "running"
                        results[name].stack = task["name"] if "members" in task else None
            for name, outcome in pool.wait(timeout=0.25):
                task = tasks.pop(name)
                wall = time.monotonic() - started.pop(name)
                if signals and (outcome is None or outcome.get("died")):
                    outcome = {"status": "interrupted", "error": None}  # we stopped it
                elif outcome is None:
                    outcome = {"status": "failed", "error": "cancelled", "traceback": None}
                for member in _members(task):
                    run = results[member]
                    if "runs" in outcome and member not in outcome["runs"]:
                        continue  # done before: the stack skipped it
                    run.wall_time = wall
                    own = outcome["runs"][member] if "runs" in outcome else outcome
                    if "members" in task and "runs" not in outcome and \
                            (run.run_dir / "summary.json").is_file():  # before its stack died
                        message = diverged(run.run_dir)
                        own = {"status": "failed" if message else "done", "error": message}
                    run.status, run.error = own["status"], own["error"]
                    _record_error(out, run, own.get("traceback"))
                    if "members" not in task:
                        progress.finished(run)
                _write_index(out, list(results.values()))
                if "members" in task:
                    stack = _stack_result(task, results, wall)
                    stacks.append(stack)
                    progress.say(f"{stack.name}: {stack.describe()}" + "".join(
                        f"\n  {r.name}: {r.status}: {r.error}"
                        for r in (results[m] for m in _members(task)) if r.error))
            progress.update()
    return signal.Signals(signals[0]).name if signals else None


def _members(task: dict[str, Any]) -> list[str]:
    """The names of the runs a task trains."""
    return [m["name"] for m in task["members"]] if "members" in task else [task["name"]]


def _stack_result(task: dict[str, Any], results: dict[str, RunResult],
                  wall: float) -> StackResult:
    """What a stack did this time, with its stack.json's throughput (when it wrote one)."""
    throughput = None
    for member in task["members"]:
        try:
            record = json.loads((Path(member["run_dir"]) / STACK_FILE).read_text())
        except (OSError, ValueError):
            continue
        if isinstance(record, dict) and isinstance(record.get("throughput"), dict):
            throughput = record["throughput"]
            break
    names = [m["name"] for m in task["members"]]
    return StackResult(task["name"], tuple(m["seed"] for m in task["members"]),
                       {n: results[n].status for n in names}, wall, throughput)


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
        devices = {r.config.device for r in previous}
        hint = ""
        if len(devices) == 1 and [(r.name, r.config.replace(device="auto")) for r in previous] \
                == [(r.name, r.config.replace(device="auto")) for r in runs]:
            hint = f" (it differs in device only: rerun with --device {devices.pop()})"
        raise UserError(f"--out {out} holds a different sweep ({spec_file}){hint}; choose "
                        f"another --out to run this one")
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
              ({"name": r.name, "status": r.status, "error": r.error, "stack": r.stack,
                "wall_time": None if r.wall_time is None else f"{r.wall_time:.1f}"}
               for r in results))


def read_index(out: str | Path) -> list[dict[str, str]]:
    """The rows of DIR/sweep.csv (name, status, wall_time, error, stack: the stack it trained
    in, empty when alone)."""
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

