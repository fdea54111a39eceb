"""Where a sweep's runs execute: a fresh `spawn`ed process per run on this machine (`local`),
or a Ray task per run on a local Ray instance or a cluster (`ray`).

A backend starts runs (`start(task)`, the task `worker.run_one` takes), reports the ones that
ended (`wait(timeout)`: name and result, None for one the sweep stopped), stops them (`stop`:
gently, they checkpoint; or by force) and cleans up (`close`). `limit` is how many runs it
keeps going at once.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
from typing import Any, Protocol

from mintime.errors import UserError
from mintime.runtime import one_line
from mintime.sweep.worker import run_one

BACKENDS = ("local", "ray")


class Backend(Protocol):
    """What the scheduler needs of a backend (see the module docstring)."""

    limit: int

    def start(self, task: dict[str, Any]) -> None: ...

    def wait(self, timeout: float) -> list[tuple[str, dict[str, Any] | None]]: ...

    def stop(self, force: bool) -> None: ...

    def close(self) -> None: ...


def make_backend(name: str, workers: int | None, address: str | None) -> Backend:
    """The backend `name` ("local" or "ray"); Ray is started (or found missing) here."""
    return RayBackend(workers, address) if name == "ray" else LocalBackend(workers)


def cpu_count() -> int:
    """The cores this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


class LocalBackend:
    """One fresh `spawn`ed process per run (a run starts like `mintime train` would)."""

    def __init__(self, workers: int | None) -> None:
        import multiprocessing

        self._context = multiprocessing.get_context("spawn")
        self.limit = workers or cpu_count()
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


class RayBackend:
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
                    ray.init(num_cpus=workers or cpu_count(), include_dashboard=False,
                             **quiet)
            except (ConnectionError, RuntimeError, ValueError) as error:
                at = f" at {address}" if address else ""
                raise UserError(f"cannot start Ray{at}: {one_line(error, with_type=True)}"
                                ) from None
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
                result = {"status": "failed", "error": one_line(error, with_type=True),
                          "traceback": None,
                          "died": True}
            ended.append((name, result))
        return ended

    def stop(self, force: bool) -> None:
        # force=False raises KeyboardInterrupt in the task through its SIGINT handler: the
        # training loop checkpoints and returns. force=True kills the worker.
        for ref in self._running:
            self._ray.cancel(ref, force=force)

    def close(self) -> None:
        if self._running:
            self.stop(force=True)
            self._running.clear()
        if self._started:
            self._ray.shutdown()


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
