"""The watchdog process: stops a robot when the process running its policy stops, even SIGKILLed.

`SafeDevice`'s watchdog is a thread of the policy process: it catches a stalled loop, but it
dies with the process. A robot whose protocol has no command timeout of its own (the Create 2's
Open Interface, the Vector's SDK) then drives on at its last wheel speeds. `WatchdogProcess`
is the layer that survives the policy process:

- ``WatchdogProcess(stopper, options, timeout, name).start()`` runs
  ``python -m mintime.robots.watchdog_process SPEC`` (a plain subprocess, in its own session
  so a Ctrl-C or a kill of the policy's process group does not reach it; it ignores SIGINT and
  SIGTERM). ``stopper`` is ``"module:factory"``; the process imports it and calls
  ``factory(**options)`` (`options`: plain JSON data) to open **its own connection** to the
  device (the Create 2's serial port, a Vector SDK connection), an object with ``stop()`` and
  ``close()``. `start` returns once that connection is open (a `UserError` with the process's
  one line when it could not open it).
- The policy process holds the write end of a pipe whose read end only the watchdog holds.
  The driver writes one byte per command it sends (`beat`: ``h`` while the robot moves, ``r``
  when the command was a stop, so nothing needs watching), non-blocking: a microsecond each.
- The watchdog stops the device (``stopper.stop()``, once):
  - at **EOF** on the pipe: the policy process ended without a clean close (SIGKILL, a
    crash): at once, whatever was last beaten; then it closes its connection and exits;
  - after `timeout` seconds with no byte while the robot moves (``h`` was last): the policy
    process hangs; re-armed by the next ``h`` (as `Watchdog`); the driver gives
    ``WATCHDOG_CYCLES`` command periods;
  - when its parent changed (the policy process is gone, but a process forked from it still
    holds the pipe's write end, so no EOF comes): it stops and exits; the silence timeout
    stops the robot before that.
- `close()` (a clean close; the driver calls it after its own stop and before it closes its
  connection) writes ``c`` and closes the pipe: the watchdog exits **without** a stop, so no
  stop lands after the driver's close (on a robot already told to end its session, or on
  another session's robot). It waits for the exit (and kills a watchdog that overstays).
- The watchdog never outlives its purpose: it exits after EOF, after a clean close, or when
  orphaned; it holds no other resource. `problem()` says when it has ended early or stopped
  reading (its pipe is broken or full): the driver reports that as unsafe, since the robot
  has then lost its kill-safe stop.

Each stop writes one line to stderr (``mintime watchdog (NAME): ...: stopped``). The drivers
start it in real time only (the kill-safe mode); non-real-time simulated runs have none, so
they stay deterministic. Tested in tests/test_robot_kill_mobile.py: SIGKILL of a process
running a Create 2 or a Vector task while it moves (the simulator applies the stop within two
control periods of the kill, timed on the simulator's side), a hung owner (silence), a clean
close (no stop, the process gone), the re-arm, a stopper that cannot open.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import select
import subprocess
import sys
import time
from typing import Any, Protocol

from mintime.errors import UserError
from mintime.runtime import ignore_stop_signals, one_line

#: The bytes on the heartbeat pipe.
BEAT = b"h"       # a moving command went out: the silence timeout restarts
REST = b"r"       # a stop went out: nothing to watch until the next BEAT
CLOSE = b"c"      # a clean close: exit at EOF without a stop
#: How long `start` waits for the process to open its connection (an import under load).
START_TIMEOUT = 30.0
#: How often an idle watchdog checks that its parent is still there (s).
PARENT_POLL = 0.5
#: How long `close` waits for the process to exit before it kills it (s).
EXIT_TIMEOUT = 5.0


class Stopper(Protocol):
    """The watchdog's own connection to one device (made by ``factory(**options)``)."""

    def stop(self) -> None: ...

    def close(self) -> None: ...


class WatchdogProcess:
    """A separate process that stops a device when this process stops beating (module
    docstring). `timeout`: seconds of silence while moving before it stops the device."""

    def __init__(self, stopper: str, options: dict[str, Any], timeout: float,
                 name: str = "robot") -> None:
        if ":" not in stopper:
            raise ValueError(f"stopper must be 'module:factory', got {stopper!r}")
        if not timeout > 0:
            raise ValueError(f"the watchdog timeout must be positive, got {timeout!r}")
        self.stopper = stopper
        self.options = dict(options)
        self.timeout = float(timeout)
        self.name = str(name)
        self.process: subprocess.Popen | None = None
        self._fd: int | None = None
        self._problem: str | None = None
        self.beats = 0

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process is not None else None

    def start(self, timeout: float = START_TIMEOUT) -> None:
        """Start the process; return once it holds its own connection to the device."""
        if self.process is not None:
            return
        read_end, write_end = os.pipe()    # both non-inheritable; pass_fds hands on one
        spec = {"stopper": self.stopper, "options": self.options, "timeout": self.timeout,
                "name": self.name, "fd": read_end}
        try:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "mintime.robots.watchdog_process", json.dumps(spec)],
                pass_fds=(read_end,), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                start_new_session=True)
        except BaseException:
            os.close(write_end)
            raise
        finally:
            os.close(read_end)
        self._fd = write_end
        os.set_blocking(write_end, False)
        line = self._ready_line(timeout)
        if line != "ready":
            self.abandon()
            detail = line.removeprefix("error: ") if line else "no answer"
            raise UserError(f"the watchdog process for the {self.name} did not start: "
                            f"{detail}")

    def _ready_line(self, timeout: float) -> str:
        assert self.process is not None and self.process.stdout is not None
        out = self.process.stdout
        deadline = time.monotonic() + timeout
        data = b""
        while not data.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([out], [], [], left)[0]:
                return f"no answer within {timeout:g} s"
            chunk = os.read(out.fileno(), 1024)
            if not chunk:
                break
            data += chunk
        out.close()
        return data.decode(errors="replace").strip()

    def beat(self, moving: bool = True) -> None:
        """A command went out (`moving`: not a stop). One non-blocking byte; never raises."""
        if self._fd is None:
            return
        try:
            os.write(self._fd, BEAT if moving else REST)
            self.beats += 1
        except BlockingIOError:
            self._problem = "the watchdog process stopped reading its heartbeat"
        except OSError as error:
            self._problem = f"the watchdog process is gone ({one_line(error)})"

    def problem(self) -> str | None:
        """Why the robot is no longer watched (the process ended, its pipe broke), or None."""
        if self._problem is None and self.process is not None and self._fd is not None:
            code = self.process.poll()
            if code is not None:
                self._problem = f"the watchdog process ended (exit {code})"
        return self._problem

    def close(self) -> None:
        """A clean close: the watchdog exits without a stop (waited for; idempotent)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            # Non-blocking: a watchdog that stopped reading must not hang the close (it then
            # gets EOF without CLOSE, and is killed if it overstays).
            with contextlib.suppress(OSError):
                os.write(fd, CLOSE)
            os.close(fd)
        self._reap()

    def abandon(self) -> None:
        """End as if this process had died: the watchdog stops the device, then exits."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)     # EOF without CLOSE: a watchdog that did open stops, then exits
        self._reap()

    def _reap(self) -> None:
        process = self.process
        if process is None:
            return
        try:
            process.wait(timeout=EXIT_TIMEOUT)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        if process.stdout is not None:
            process.stdout.close()

    def __enter__(self) -> WatchdogProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- the watchdog's side ---------------------------------------------------------------------
def _say(name: str, text: str) -> None:
    with contextlib.suppress(OSError, ValueError):
        sys.stderr.write(f"mintime watchdog ({name}): {text}\n")
        sys.stderr.flush()


def make_stopper(spec: str, options: dict[str, Any]) -> Stopper:
    """``module:factory`` called with `options`: the watchdog's own device connection."""
    module, _, factory = spec.partition(":")
    return getattr(importlib.import_module(module), factory)(**options)


def watch(fd: int, stopper: Stopper, timeout: float, name: str, parent: int) -> str:
    """The watchdog's loop over the heartbeat pipe `fd` (module docstring); returns why it
    ended: "closed" (clean), "eof" or "orphaned" (after a stop)."""
    moving = False
    last = time.monotonic()

    def stop(why: str) -> None:
        try:
            stopper.stop()
            _say(name, f"{why}: stopped")
        except Exception as error:
            _say(name, f"{why}: stopping failed: {one_line(error, with_type=True)}")

    while True:
        wait = last + timeout - time.monotonic() if moving else PARENT_POLL
        readable = select.select([fd], [], [], max(0.0, min(wait, PARENT_POLL)))[0]
        if readable:
            data = os.read(fd, 4096)
            if not data:
                stop("the policy process ended")
                return "eof"
            if CLOSE in data:
                while os.read(fd, 4096):   # until the owner closes its end
                    pass
                return "closed"
            last = time.monotonic()
            moving = data[-1:] == BEAT
        elif moving and time.monotonic() - last >= timeout:
            moving = False
            stop(f"no command for {1e3 * (time.monotonic() - last):.0f} ms "
                 f"(limit {1e3 * timeout:.0f} ms)")
        if os.getppid() != parent:
            stop("the policy process is gone")
            return "orphaned"


def main(argv: list[str]) -> int:
    """The watchdog process: ``python -m mintime.robots.watchdog_process SPEC``."""
    ignore_stop_signals()
    spec = json.loads(argv[0])
    name = str(spec["name"])
    parent = os.getppid()
    try:
        stopper = make_stopper(spec["stopper"], spec["options"])
    except Exception as error:
        print(f"error: {one_line(error)}", flush=True)
        return 2
    try:
        print("ready", flush=True)
        sys.stdout.close()
        watch(int(spec["fd"]), stopper, float(spec["timeout"]), name, parent)
    finally:
        with contextlib.suppress(Exception):
            stopper.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
