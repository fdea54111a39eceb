"""Where a sweep's units (a run, or with `--batched` a stack of seeds) execute: a fresh
`spawn`ed process per unit on this machine (`local`), or a Ray task per unit on a local Ray
instance or a cluster (`ray`; a stack on CUDA asks for one GPU: `ray_resources`).

A backend starts units (`start(task)`, the task `worker.run_task` takes), reports the ones that
ended (`wait(timeout)`: name and result, None for one the sweep stopped), stops them (`stop`:
gently, they checkpoint; or by force) and cleans up (`close`). `limit` is how many units it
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
from mintime.sweep.worker import run_task

BACKENDS = ("local", "ray")


class Backend(Protocol):
    """What the scheduler needs of a backend (see the module docstring)."""

    limit: int

    def start(self, task: dict[str, Any]) -> None: ...

    def wait(self, timeout: float) -> list[tuple[str, dict[str, Any] | None]]: ...

    def stop(self, force: bool) -> None: ...

    def close(self) -> None: ...


def make_backend(name: str, workers: int | None, address: str | None,
                 gpus: bool = False) -> Backend:
    """The backend `name` ("local" or "ray"); Ray is started (or found missing) here. `gpus`:
    some task asks for a GPU (`ray_resources`), so a Ray cluster must have one."""
    return RayBackend(workers, address, gpus) if name == "ray" else LocalBackend(workers)


def ray_resources(task: dict[str, Any]) -> dict[str, int]:
    """The Ray resources of a task: one CPU; a stack on CUDA one GPU as well (a run alone
    asks for none: runs share a machine's GPU, as before)."""
    if "members" in task and str(task["config"].get("device", "")).startswith("cuda"):
        return {"num_cpus": 1, "num_gpus": 1}
    return {"num_cpus": 1}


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
    """Each unit a Ray task (`ray_resources`) calling `run_task`, on a local instance or a
    cluster."""

    def __init__(self, workers: int | None, address: str | None, gpus: bool = False) -> None:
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
        resources = ray.cluster_resources()
        if gpus and resources.get("GPU", 0) < 1:
            if self._started:
                ray.shutdown()
            raise UserError("--device cuda: the Ray cluster has no GPU (ray start --num-gpus, "
                            "or --device cpu)")
        self.limit = workers or max(1, int(resources.get("CPU", 1)))
        self._task = ray.remote(num_cpus=1, max_retries=0)(run_task)
        self._running: dict[Any, str] = {}  # object ref -> name

    def start(self, task: dict[str, Any]) -> None:
        ref = self._task.options(**ray_resources(task)).remote(task)
        self._running[ref] = task["name"]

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
            except ray.exceptions.RayError as error:  # the worker died (run_task never raises)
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
    """The local backend's worker process: one unit, its result sent back over a pipe."""
    # Its own process group: a Ctrl-C in the terminal reaches only the sweep, which stops
    # each run with one SIGTERM (a second signal during the checkpoint would cut it short).
    os.setpgrp()
    _stop_when_parent_dies()
    result = run_task(task)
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
