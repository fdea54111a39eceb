"""One unit of a sweep, in a worker process: `run_one` trains, resumes or skips one run,
`run_stack` a stack of runs that differ only in seed (`--batched`), as one stacked learner.

`run_task` (either of them) is the worker function of both backends (a fresh `spawn`ed process
per unit with the local backend, a Ray task with the Ray backend), so one unit's failure or
crash fails that unit only. A run directory is "new", "partial" (it has no summary.json: resume
it from its newest checkpoint) or "done" (`run_state`); one that holds something else is
refused.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import sys
import time
import traceback
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

from mintime.errors import TrainingDiverged, UserError
from mintime.runtime import STOP_SIGNALS, configure_torch, one_line, stop_signals
from mintime.sweep.stacking import STACK_FILE

if TYPE_CHECKING:
    from mintime.config import TrainConfig


def trainer() -> ModuleType:
    """Where the sweep's runs are trained: the module with `train`, `resume`, `train_stacked`
    and `check_task`
    (imported when first used, so that importing the sweep imports no trainer)."""
    from mintime import training as module

    return module


def run_state(path: Path, config: TrainConfig) -> str:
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


def stack_group(path: Path) -> tuple[str, ...] | None:
    """The names of the runs of the stacked group whose member `path` is (its stack.json's
    run_dirs), or None for a directory that holds no stack.json."""
    try:
        record = json.loads((path / STACK_FILE).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as error:
        raise UserError(f"{path / STACK_FILE} is unreadable ({error}); move the run away to "
                        f"rerun it") from None
    return tuple(Path(p).name for p in record.get("run_dirs", ()))


def diverged(path: Path) -> str | None:
    """The message of a finished run that a non-finite loss stopped (a seed of a stack: its
    summary.json says "diverged"), else None."""
    try:
        summary = json.loads((path / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    message = summary.get("diverged") if isinstance(summary, dict) else None
    return None if message is None else f"diverged: {message}"


def stack_refusal(config: TrainConfig) -> str | None:
    """Why runs of `config` cannot be trained as a stack (`training.train_stacked` takes only
    `--mode sync` runs of vector-observation tasks: `check_stackable`, and a pixel task's
    observations are images), or None when they can. Found before any file is written."""
    try:
        trainer().check_stackable(config)
    except UserError as error:
        return str(error)
    import gymnasium as gym

    from mintime.registry import make

    options = config.env_options()
    if options.get("time_limit") == "auto":
        options["time_limit"] = 1
    env = make(config.env, formulation=config.formulation, **options)
    try:
        if isinstance(env.observation_space, gym.spaces.Dict):
            return f"{config.env} is a pixel task; only vector observations stack"
    finally:
        env.close()
    return None


def _leftover(path: Path) -> bool:
    """What a run directory holds before its config.yaml: empty folders, a temporary file."""
    return (path.is_dir() and not any(path.iterdir())) or path.name.endswith(".tmp")


class _Stopped(Exception):
    """A stop signal arrived while the run was not in its training loop."""


def run_one(task: dict[str, Any]) -> dict[str, Any]:
    """Train, resume or skip one run; the worker function of both backends. Never raises.

    `task`: {"name", "run_dir", "log", "config" (a TrainConfig dict)}. Returns {"status",
    "error", "traceback"}. Output goes to the log file. SIGINT / SIGTERM stop the run: inside
    the training loop the actor loop checkpoints and returns; before or after it, `_Stopped`.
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
            return {"status": "failed", "error": error_line(error), "traceback": trace}
        print(f"=== {status}", flush=True)
        return {"status": status, "error": None, "traceback": None}


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """The backends' worker function: a stack (`task["members"]`) or one run. Never raises."""
    return run_stack(task) if "members" in task else run_one(task)


def run_stack(task: dict[str, Any]) -> dict[str, Any]:
    """Train or resume a stack of runs that differ only in seed as one stacked learner
    (`training.train_stacked`); never raises.

    `task`: {"name", "log", "config" (the runs' TrainConfig dict, any seed), "members": [{"name",
    "run_dir", "seed"}]}. Returns {"runs": {name: {"status", "error", "traceback"}}} for every
    member that was not finished before. A stopped group's members are "interrupted"; an
    exception fails every member it left unfinished; a seed that diverged fails alone.
    """
    members = task["members"]
    with _output_to(Path(task["log"])), _stop_on_signals():
        print(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {task['name']}: stack of "
              f"{len(members)} seeds on {socket.gethostname()} (pid {os.getpid()})", flush=True)
        before: dict[str, str] = {}  # each member's state before: new, partial or done
        codes: dict[int, int] = {}
        try:
            codes = _train_stack(task, before)
        except (_Stopped, KeyboardInterrupt):
            print("stopped outside its training loop; rerun the sweep to continue", flush=True)
            failure: dict[str, Any] = {"status": "interrupted", "error": None,
                                       "traceback": None}
        except Exception as error:
            trace = traceback.format_exc()
            print(trace, file=sys.stderr, flush=True)
            failure = {"status": "failed", "error": error_line(error), "traceback": trace}
        else:
            failure = {"status": "interrupted", "error": None, "traceback": None}
        runs = {}
        for member in members:
            path = Path(member["run_dir"])
            if before.get(member["name"]) == "done":
                continue
            if (path / "summary.json").is_file():
                message = diverged(path) or (
                    "diverged" if codes.get(member["seed"], 0) != 0 else None)
                runs[member["name"]] = (
                    {"status": "failed", "error": message, "traceback": message}
                    if message else {"status": "resumed" if before.get(member["name"]) ==
                                     "partial" else "done", "error": None, "traceback": None})
            else:  # the training loop returns without summary.json when a signal stopped it
                runs[member["name"]] = dict(failure)
        print("=== " + ", ".join(f"{n}: {r['status']}" for n, r in runs.items()), flush=True)
        return {"runs": runs}


def _train_stack(task: dict[str, Any], before: dict[str, str]) -> dict[int, int]:
    """Train the stack; returns each seed's exit status, and puts each member's state before
    ("new", "partial", "done") in `before`."""
    config = _task_config(task)
    seeds = [member["seed"] for member in task["members"]]
    paths = [Path(member["run_dir"]) for member in task["members"]]
    for member, path in zip(task["members"], paths, strict=True):
        before[member["name"]] = run_state(path, config.replace(seed=member["seed"]))
        if before[member["name"]] == "new" and path.exists():
            _clear_leftovers(path)  # a new member of a stack has no directory yet
            path.rmdir()
    print(f"stacked seeds {', '.join(map(str, seeds))} on device {config.device}: "
          + ", ".join(f"{p.name} {before[m['name']]}"
                      for m, p in zip(task["members"], paths, strict=True)), flush=True)
    return trainer().train_stacked(config, seeds, paths, quiet=True)


def _task_config(task: dict[str, Any]) -> TrainConfig:
    """The task's config; torch on one thread when the config leaves `threads` unset."""
    import torch

    from mintime.config import TrainConfig

    config = TrainConfig.from_dict(task["config"], source=task["name"])
    if config.threads is None:
        # N runs on N cores: one torch thread each (oversubscribed torch threads collapse).
        configure_torch(1)
    print(f"torch threads: {torch.get_num_threads()}", flush=True)
    return config


def _clear_leftovers(path: Path) -> None:
    """Empty the directory of a run killed while being created (`_leftover`s only)."""
    if path.exists():
        for leftover in path.iterdir():
            if leftover.is_dir():
                leftover.rmdir()
            else:
                leftover.unlink()


def _train_or_resume(task: dict[str, Any]) -> str:
    config = _task_config(task)
    path = Path(task["run_dir"])
    state = run_state(path, config)
    if state == "done":
        return "skipped"
    if state == "partial":
        print(f"resuming {path}", flush=True)
        trainer().resume(path, quiet=True)
        finished = "resumed"
    else:
        _clear_leftovers(path)
        print(f"starting {path}", flush=True)
        trainer().train(config, path, quiet=True)
        finished = "done"
    # The training loop returns 0 without summary.json when a signal stopped it (checkpointed).
    return finished if (path / "summary.json").is_file() else "interrupted"


def error_line(error: BaseException) -> str:
    """A run's error as one line: the message of the user's errors and of a diverged run, the
    type's name in front of anything else's (a bug, a driver's error)."""
    return one_line(error, with_type=not isinstance(error, UserError | TrainingDiverged))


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
    """SIGINT / SIGTERM raise `_Stopped` (once) outside the training loop, which installs its
    own handlers (checkpoint, then return) while it runs."""
    def stop(signum: int) -> None:
        for sig in STOP_SIGNALS:
            signal.signal(sig, signal.SIG_IGN)  # the first signal is the one that counts
        raise _Stopped(signal.Signals(signum).name)

    with stop_signals(stop):
        yield
