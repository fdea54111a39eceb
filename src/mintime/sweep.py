"""`mintime sweep`: many training runs from one base config and a grid, locally or on Ray.

A sweep file holds a base config (any `TrainConfig` fields) and a grid (field -> list of values);
every combination of grid values, in grid order, is one run::

    base: {env: reacher-easy, steps: 100000, time_limit: 1000}
    grid: {formulation: [min-time, guiding, contact], seed: [0, 1, 2]}

A grid value that does not apply to a run's formulation (a time limit for a guiding run, see
`config.FORMULATION_FIELDS`) is ignored for that run: it is left out of the run's config and its
name, so two cells that differ only in it are one run, trained once.

The sweep directory (`--out`) is written only here and by the runs themselves::

    DIR/sweep.yaml          the spec, as given (a rerun with a different spec is refused)
    DIR/sweep.csv           name, status, wall_time, error of every run (rewritten atomically)
    DIR/runs/NAME/          normal run directories (`mintime train`'s), summary.json when done
    DIR/logs/NAME.log       each run's stdout and stderr, appended per attempt
    DIR/errors/NAME.txt     the traceback of a run that failed (removed once it succeeds)

Run names are the applicable grid values as `field=value` joined by commas, in grid order
(`formulation=min-time,seed=0`); characters other than letters, digits and `._+-` become `_`,
lists are joined with `-` (`hidden=64-64`). A grid with no applicable fields names its one run
`base`.

A rerun of the same sweep resumes it: runs with `summary.json` are skipped untouched, runs with
a run directory are resumed from their newest checkpoint (`loop.resume`), the rest start. Each
run is trained in its own process (a fresh `spawn`ed one per run with the local backend, a Ray
task with the Ray backend) by `run_one`, so one run's failure or crash fails that run only.
"""

from __future__ import annotations

import contextlib
import csv
import io
import itertools
import logging
import os
import re
import signal
import socket
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from mintime.errors import UserError

if TYPE_CHECKING:
    import argparse

    from mintime.config import TrainConfig

#: What happened to a run in this invocation of the sweep.
#: done: trained to the end; resumed: continued from a checkpoint to the end; skipped: already
#: done before; failed: raised (see errors/NAME.txt) or its process died; interrupted: stopped
#: by a signal, checkpointed, resumable; pending: never started (the sweep was stopped first).
STATUSES = ("done", "resumed", "skipped", "failed", "interrupted", "pending", "running")
FINISHED = ("done", "resumed", "skipped")
INDEX_COLUMNS = ("name", "status", "wall_time", "error")
BACKENDS = ("local", "ray")
_NAME_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]")
_MAX_NAME = 200


# -- the spec and its runs ----------------------------------------------------------------
@dataclass(frozen=True)
class SweepSpec:
    """A sweep: `base` config fields and a `grid` of field -> values (plain YAML data)."""

    base: dict[str, Any]
    grid: dict[str, list[Any]]
    #: Where it came from, for messages: the file's path, or "sweep" for one built in code.
    source: str = "sweep"

    def to_yaml(self) -> str:
        return yaml.safe_dump({"base": self.base, "grid": self.grid}, sort_keys=False)


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: its name (its directory under runs/) and its full config."""

    name: str
    config: TrainConfig
    #: The grid values that make this run (those that apply to its formulation), by field.
    values: dict[str, Any] = field(default_factory=dict)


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


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and check a sweep file (UserError, one line, for anything wrong with it)."""
    from mintime.files import read_yaml

    data = read_yaml(path, "sweep file")
    return as_spec(data, source=str(path))


def as_spec(spec: SweepSpec | Mapping[str, Any], source: str = "sweep") -> SweepSpec:
    """A SweepSpec from a spec or a plain {"base": {...}, "grid": {...}} mapping, checked:
    known fields only, grid values non-empty lists, and every run's config valid."""
    if isinstance(spec, SweepSpec):
        data: Any = {"base": spec.base, "grid": spec.grid}
        source = spec.source
    else:
        data = spec
    from mintime.config import RECORD_FIELDS, TrainConfig

    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise UserError(f"{source}: expected a mapping with base and grid")
    extra = sorted(set(data) - {"base", "grid"}, key=str)
    if extra:
        raise UserError(f"{source}: unknown key(s) {', '.join(map(str, extra))} "
                        f"(a sweep has base and grid)")
    known = {f.name for f in fields(TrainConfig)} - set(RECORD_FIELDS)
    parts = {}
    for part in ("base", "grid"):
        value = data.get(part) or {}
        if not isinstance(value, Mapping):
            raise UserError(f"{source}: {part} must be a mapping of config fields, "
                            f"got {value!r}")
        unknown = sorted(set(value) - known, key=str)
        if unknown:
            raise UserError(f"{source}: unknown config field(s) in {part}: "
                            f"{', '.join(map(str, unknown))}")
        parts[part] = {str(k): _plain(v) for k, v in value.items()}
    for name, values in parts["grid"].items():
        if not isinstance(values, list) or not values:
            raise UserError(f"{source}: grid.{name} must be a non-empty list of values, "
                            f"got {values!r}")
    checked = SweepSpec(base=parts["base"], grid=parts["grid"], source=source)
    expand(checked)  # every run's config is valid and the names are unique
    return checked


def expand(spec: SweepSpec | Mapping[str, Any]) -> list[SweepRun]:
    """The sweep's runs in grid order (the last grid field varies fastest), de-duplicated:
    a grid value that does not apply to the run's formulation is dropped from that run."""
    if not isinstance(spec, SweepSpec):
        spec = as_spec(spec)
    from mintime.config import FORMULATION_FIELDS, TrainConfig, dump_config

    optional = set().union(*FORMULATION_FIELDS.values())
    default_formulation = TrainConfig().formulation
    runs: list[SweepRun] = []
    by_name: dict[str, str] = {}  # name -> the config it stands for (as YAML)
    for cell in itertools.product(*spec.grid.values()):
        values = dict(zip(spec.grid, cell, strict=True))
        formulation = values.get("formulation", spec.base.get("formulation",
                                                              default_formulation))
        own = FORMULATION_FIELDS.get(formulation, ())
        values = {k: v for k, v in values.items() if k not in optional or k in own}
        # The name is built from the checked values (0.0003 and "3e-4" are one value).
        config = _config(spec, values)
        name = ",".join(f"{k}={_name_value(getattr(config, k))}" for k in values) or "base"
        if len(name) > _MAX_NAME:
            raise UserError(f"{spec.source}: run name too long ({len(name)} characters): "
                            f"use fewer or shorter grid values")
        text = dump_config(config)
        if name in by_name:
            if by_name[name] != text:
                raise UserError(f"{spec.source}: two different runs would both be named "
                                f"{name}; make their grid values differ in letters or digits")
            continue  # the same run again (a value ignored by its formulation)
        by_name[name] = text
        runs.append(SweepRun(name=name, config=config,
                             values={k: getattr(config, k) for k in values}))
    return runs


def _config(spec: SweepSpec, values: dict[str, Any]) -> TrainConfig:
    from mintime.config import TrainConfig

    where = spec.source if not values else \
        f"{spec.source} ({', '.join(f'{k}={v}' for k, v in values.items())})"
    try:
        return TrainConfig.from_dict({**spec.base, **values}, source=where)
    except UserError as error:  # TrainConfig's own checks do not name the source
        message = str(error)
        raise UserError(message if message.startswith(where) else f"{where}: {message}") \
            from None


def _plain(value: Any) -> Any:
    """YAML-safe data: tuples become lists (a spec built in code may hold them)."""
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


def _name_value(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value).lower()
    if isinstance(value, list | tuple):
        return "-".join(_name_value(v) for v in value)
    if isinstance(value, Mapping):
        return "_".join(f"{k}-{_name_value(v)}" for k, v in value.items())
    return _NAME_UNSAFE.sub("_", str(value)) or "_"


# -- the sweep directory ------------------------------------------------------------------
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
    from mintime.rundir import atomic_write_text

    try:
        for sub in ("runs", "logs", "errors"):
            (out / sub).mkdir(parents=True, exist_ok=True)
        if not exists:
            atomic_write_text(out / "sweep.yaml", spec.to_yaml())
    except OSError as error:
        raise UserError(f"cannot create sweep directory {out}: {error.strerror}") from None


def _write_index(out: Path, results: list[RunResult]) -> None:
    from mintime.rundir import atomic_write_text

    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(INDEX_COLUMNS)
    for r in results:
        wall = "" if r.wall_time is None else f"{r.wall_time:.1f}"
        writer.writerow([r.name, r.status, wall, r.error or ""])
    atomic_write_text(out / "sweep.csv", text.getvalue())


def read_index(out: str | Path) -> list[dict[str, str]]:
    """The rows of DIR/sweep.csv (name, status, wall_time, error)."""
    with open(Path(out) / "sweep.csv", newline="") as f:
        return list(csv.DictReader(f))


def _run_state(path: Path, config: TrainConfig) -> str:
    """"new", "partial" (a run directory without summary.json) or "done"; UserError when the
    path holds something else: not a run directory, or a run with another config."""
    from mintime.config import load_config

    if not path.exists():
        return "new"
    if not path.is_dir():
        raise UserError(f"{path} is not a directory")
    if not (path / "config.yaml").is_file():
        if all(_leftover(p) for p in path.iterdir()):
            return "new"  # killed while RunDir.create was making it
        raise UserError(f"{path} exists and is not a run directory (no config.yaml); "
                        f"move it away to rerun it")
    saved = load_config(path / "config.yaml")
    if config.time_limit == "auto" and saved.auto_time_limit is not None:
        saved = saved.replace(time_limit="auto", auto_time_limit=None)  # --time-limit auto
    if saved != config:
        raise UserError(f"{path} holds a run with another config than the sweep's; move it "
                        f"away to rerun it")
    return "done" if (path / "summary.json").is_file() else "partial"


def _leftover(path: Path) -> bool:
    """What a run directory holds before its config.yaml: empty folders, a temporary file."""
    return (path.is_dir() and not any(path.iterdir())) or path.name.endswith(".tmp")


# -- one run, in a worker process -----------------------------------------------------------
class _Stopped(Exception):
    """A stop signal arrived while the run was not in its training loop."""


def run_one(task: dict[str, Any]) -> dict[str, Any]:
    """Train, resume or skip one run; the worker function of both backends. Never raises.

    `task`: {"name", "run_dir", "log", "config" (a TrainConfig dict)}. Returns {"status",
    "error", "traceback"}. Output goes to the log file. SIGINT / SIGTERM stop the run: inside
    the training loop the Trainer checkpoints and returns; before or after it, `_Stopped`.
    """
    with _output_to(Path(task["log"])), _stop_on_signals():
        print(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {task['name']} on "
              f"{socket.gethostname()} (pid {os.getpid()})", flush=True)
        try:
            status = _train_or_resume(task)
        except (_Stopped, KeyboardInterrupt):
            print("stopped before its training loop; rerun the sweep to continue", flush=True)
            return {"status": "interrupted", "error": None, "traceback": None}
        except Exception as error:
            trace = traceback.format_exc()
            print(trace, file=sys.stderr, flush=True)
            return {"status": "failed", "error": _one_line(error), "traceback": trace}
        print(f"=== {status}", flush=True)
        return {"status": status, "error": None, "traceback": None}


def _train_or_resume(task: dict[str, Any]) -> str:
    import torch

    from mintime.config import TrainConfig
    from mintime.loop import resume, train

    config = TrainConfig.from_dict(task["config"], source=task["name"])
    if config.threads is None:
        # N runs on N cores: one torch thread each (oversubscribed torch threads collapse).
        torch.set_num_threads(1)
    print(f"torch threads: {torch.get_num_threads()}", flush=True)
    path = Path(task["run_dir"])
    state = _run_state(path, config)
    if state == "done":
        return "skipped"
    if state == "partial":
        print(f"resuming {path}", flush=True)
        resume(path, quiet=True)
        finished = "resumed"
    else:
        if path.exists():
            for leftover in path.iterdir():  # of a run killed while being created
                if leftover.is_dir():
                    leftover.rmdir()
                else:
                    leftover.unlink()
        print(f"starting {path}", flush=True)
        train(config, path, quiet=True)
        finished = "done"
    # The Trainer returns 0 without summary.json when a signal stopped it (checkpointed).
    return finished if (path / "summary.json").is_file() else "interrupted"


def _one_line(error: BaseException) -> str:
    from mintime.loop import TrainingDiverged

    text = (str(error).strip().splitlines() or [""])[0]
    if isinstance(error, UserError | TrainingDiverged):
        return text
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


@contextlib.contextmanager
def _output_to(log: Path) -> Iterator[None]:
    """Send this process's stdout and stderr (file descriptors 1 and 2, so native code's
    output too) to `log`, appending; restore them afterwards (a Ray worker runs many tasks)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(log, "ab") as f:
        os.dup2(f.fileno(), 1)
        os.dup2(f.fileno(), 2)
    try:
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        for fd, original in zip((1, 2), saved, strict=True):
            os.dup2(original, fd)
            os.close(original)


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[None]:
    """SIGINT / SIGTERM raise `_Stopped` (once) outside the Trainer's loop, which installs its
    own handlers (checkpoint, then return) while it runs."""
    def stop(signum: int, frame: Any) -> None:
        del frame
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)  # the first signal is the one that counts
        raise _Stopped(signal.Signals(signum).name)

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _process_main(task: dict[str, Any], results: Any) -> None:
    """The local backend's worker process: one run, its result sent back over a pipe."""
    # Its own process group: a Ctrl-C in the terminal reaches only the sweep, which stops
    # each run with one SIGTERM (a second signal during the checkpoint would cut it short).
    os.setpgrp()
    _stop_when_parent_dies()
    result = run_one(task)
    with contextlib.suppress(OSError):  # the sweep is gone (SIGKILL): the run is saved anyway
        results.send(result)


def _stop_when_parent_dies() -> None:
    """SIGTERM this process when the sweep's process dies (even by SIGKILL): the run
    checkpoints and exits instead of training on, unwatched, into a rerun's way."""
    import multiprocessing
    import multiprocessing.connection

    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


# -- backends: where runs execute ---------------------------------------------------------
def _cpu_count() -> int:
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


class _LocalBackend:
    """One fresh `spawn`ed process per run (a run starts like `mintime train` would)."""

    def __init__(self, workers: int | None) -> None:
        import multiprocessing

        self._context = multiprocessing.get_context("spawn")
        self.limit = workers or _cpu_count()
        self._running: dict[str, tuple[Any, Any]] = {}  # name -> (process, result pipe)

    def start(self, task: dict[str, Any]) -> None:
        receive, send = self._context.Pipe(duplex=False)
        process = self._context.Process(target=_process_main, args=(task, send),
                                        name=f"mintime-sweep {task['name']}")
        process.start()
        send.close()
        self._running[task["name"]] = (process, receive)

    def wait(self, timeout: float) -> list[tuple[str, dict[str, Any] | None]]:
        """Runs that ended within `timeout` seconds: (name, result, or None if it died)."""
        import multiprocessing.connection

        pipes = {receive: name for name, (_, receive) in self._running.items()}
        ended = []
        for receive in multiprocessing.connection.wait(list(pipes), timeout):
            name = pipes[receive]
            process, _ = self._running.pop(name)
            try:
                result = receive.recv()
            except EOFError:  # the process died without a result
                process.join()
                result = None if process.exitcode is None else _died(process.exitcode)
            receive.close()
            process.join()
            ended.append((name, result))
        return ended

    def stop(self, force: bool) -> None:
        for process, _ in self._running.values():
            with contextlib.suppress(ProcessLookupError):
                os.kill(process.pid, signal.SIGKILL if force else signal.SIGTERM)

    def close(self) -> None:
        """Stop anything still running (only after an error in the sweep itself)."""
        self.stop(force=False)
        for process, receive in self._running.values():
            process.join(timeout=30)
            if process.is_alive():
                process.kill()
                process.join()
            receive.close()
        self._running.clear()


def _died(exitcode: int) -> dict[str, Any]:
    how = (f"killed by {signal.Signals(-exitcode).name}" if exitcode < 0
           else f"exited with status {exitcode}")
    return {"status": "failed", "error": f"worker process {how}", "traceback": None,
            "died": True}


class _RayBackend:
    """Each run a Ray task (`num_cpus=1`) calling `run_one`, on a local instance or a cluster."""

    def __init__(self, workers: int | None, address: str | None) -> None:
        try:
            import ray
        except ImportError:
            raise UserError("--backend ray needs Ray: pip install mintime[ray]") from None
        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
            # Runs write their own logs (logs/NAME.log); Ray's INFO and WARNING lines (its
            # start, token authentication) would only bury the sweep's progress.
            quiet = {"logging_level": logging.ERROR, "log_to_driver": False}
            try:
                if address:
                    ray.init(address=address, **quiet)
                else:
                    ray.init(num_cpus=workers or _cpu_count(), include_dashboard=False,
                             **quiet)
            except (ConnectionError, RuntimeError, ValueError) as error:
                at = f" at {address}" if address else ""
                raise UserError(f"cannot start Ray{at}: {_one_line(error)}") from None
            self._started = True
        self.limit = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._task = ray.remote(num_cpus=1, max_retries=0)(run_one)
        self._running: dict[Any, str] = {}  # object ref -> name

    def start(self, task: dict[str, Any]) -> None:
        self._running[self._task.remote(task)] = task["name"]

    def wait(self, timeout: float) -> list[tuple[str, dict[str, Any] | None]]:
        ray = self._ray
        if not self._running:
            return []
        ready, _ = ray.wait(list(self._running), num_returns=len(self._running),
                            timeout=timeout)
        ended = []
        for ref in ready:
            name = self._running.pop(ref)
            try:
                result = ray.get(ref)
            except ray.exceptions.TaskCancelledError:
                result = None  # stopped by the sweep
            except ray.exceptions.RayError as error:  # the worker died (run_one never raises)
                result = {"status": "failed", "error": _one_line(error), "traceback": None,
                          "died": True}
            ended.append((name, result))
        return ended

    def stop(self, force: bool) -> None:
        # force=False raises KeyboardInterrupt in the task through its SIGINT handler: the
        # Trainer checkpoints and returns. force=True kills the worker.
        for ref in self._running:
            self._ray.cancel(ref, force=force)

    def close(self) -> None:
        if self._running:
            self.stop(force=True)
            self._running.clear()
        if self._started:
            self._ray.shutdown()


# -- the sweep ----------------------------------------------------------------------------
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
            pool = _RayBackend(workers, address) if backend == "ray" else _LocalBackend(workers)
        _create_sweep_dir(out, spec, exists)
        for r in ordered:
            if r.status in ("skipped", "failed"):
                _record_error(out, r, None)
        _write_index(out, ordered)
        progress = _SweepProgress(ordered, quiet)
        skipped = sum(r.status == "skipped" for r in ordered)
        progress.say(f"sweep {out}: {_count(len(runs), 'run')}, {skipped} done before, "
                     f"{len(todo)} to run"
                     + (f" on {_count(pool.limit, backend + ' worker')}" if pool else ""))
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
            state = _run_state(result.run_dir, run.config)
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


def _schedule(pool: _LocalBackend | _RayBackend, todo: deque, results: dict[str, RunResult],
              out: Path, progress: _SweepProgress) -> str | None:
    """Keep `pool.limit` runs going until all are done or a signal stops the sweep.

    The first SIGINT / SIGTERM stops the running runs gently (they checkpoint); a second
    kills them. Returns the name of the signal that stopped the sweep, or None.
    """
    signals: list[int] = []
    started: dict[str, float] = {}

    def on_signal(signum: int, frame: Any) -> None:
        del frame
        signals.append(signum)

    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    stops = 0
    try:
        while todo or started:
            if len(signals) > stops:
                stops = len(signals)
                todo.clear()  # never started: they stay pending
                pool.stop(force=stops > 1)
                progress.say(f"{signal.Signals(signals[0]).name}: stopping "
                             f"{_count(len(started), 'running run')} (they checkpoint; rerun "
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
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return signal.Signals(signals[0]).name if signals else None


def _record_error(out: Path, run: RunResult, trace: str | None) -> None:
    """errors/NAME.txt holds a failed run's traceback; a finished run has none."""
    from mintime.rundir import atomic_write_text

    path = out / "errors" / f"{run.name}.txt"
    if run.status == "failed":
        atomic_write_text(path, (trace or run.error or "") + "\n")
    elif run.status in FINISHED:
        path.unlink(missing_ok=True)


def _check_tasks(runs: list[SweepRun]) -> None:
    """Unknown envs, formulations or env options are user errors, found before any file is
    written (each distinct task is built once)."""
    from mintime.loop import check_task

    seen = set()
    for run in runs:
        c = run.config
        key = (c.env, c.formulation, repr(sorted(c.env_options().items())))
        if key not in seen:
            seen.add(key)
            try:
                check_task(c)
            except ValueError as error:  # UserError included: mintime.make's messages
                raise UserError(f"run {run.name}: {error}") from None


# -- the progress display -------------------------------------------------------------------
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


# -- the command --------------------------------------------------------------------------
def format_table(result: SweepResult) -> str:
    """The final report: counts, then one line per run (its error, if any)."""
    counts = result.counts()
    lines = [f"sweep {result.out}: {_count(len(result.runs), 'run')}: "
             + ", ".join(f"{n} {s}" for s, n in counts.items())]
    width = max([len(r.name) for r in result.runs] + [4])
    for r in result.runs:
        wall = "" if r.wall_time is None else f"{r.wall_time:,.0f} s"
        line = f"  {r.name:<{width}}  {r.status:<11} {wall:>9}"
        lines.append(f"{line}  {r.error}" if r.error else line.rstrip())
    lines.append(f"status: {result.out / 'sweep.csv'}; runs: {result.out / 'runs'}/"
                 + (f"; errors: {result.out / 'errors'}/" if result.failed else ""))
    if result.stopped_by:
        lines.append(f"stopped by {result.stopped_by}; run the same command again to continue")
    return "\n".join(lines)


def _count(n: int, what: str) -> str:
    return f"{n} {what}" + ("" if n == 1 else "s")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of `mintime sweep`. Values are checked by `command` (one-line errors, status 2)."""
    parser.add_argument("spec", metavar="SWEEP.yaml",
                        help="base config and grid (see docs/sweeps.md)")
    parser.add_argument("--out", metavar="DIR",
                        help="the sweep directory (default: runs/sweep-NAME, NAME the file's); "
                        "rerun the same command to continue a sweep")
    parser.add_argument("--backend", default="local", metavar="local|ray",
                        help="local: a process per run on this machine; ray: a Ray task per "
                        "run (default: %(default)s)")
    parser.add_argument("--workers", default=None, metavar="N",
                        help="runs at once (default: the CPU cores; with --address, the Ray "
                        "cluster's CPUs)")
    parser.add_argument("--address", default=None, metavar="ADDR",
                        help="the Ray cluster to join (auto: the one `ray start` made here); "
                        "default: a local Ray instance")
    parser.add_argument("--quiet", action="store_true", help="no progress display")


def command(args: argparse.Namespace) -> int:
    """`mintime sweep`: run the sweep, print the table; 0 all done, 1 a run failed."""
    workers = None
    if args.workers is not None:
        try:
            workers = int(args.workers)
        except ValueError:
            raise UserError(f"--workers must be a positive integer, got {args.workers!r}") \
                from None
        if workers < 1:
            raise UserError(f"--workers must be a positive integer, got {args.workers!r}")
    spec = load_sweep(args.spec)
    out = args.out or f"runs/sweep-{Path(args.spec).stem}"
    result = run_sweep(spec, out, backend=args.backend, workers=workers, address=args.address,
                       quiet=args.quiet)
    print(format_table(result))
    return result.exit_status()
