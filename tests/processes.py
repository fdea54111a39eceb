"""Real `mintime` processes for the tests of the training loops and the remote modes."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable


def spawn(*args: str) -> subprocess.Popen:
    """`python -m mintime ARGS...` in its own process (stderr kept for the assertions)."""
    env = {**os.environ, "PYTHONHASHSEED": "0", "OMP_NUM_THREADS": "1"}
    env.pop("MINTIME_TOKEN", None)
    return subprocess.Popen([sys.executable, "-m", "mintime", *args], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait_for(predicate: Callable[[], bool], timeout: float = 120.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting{' for ' + what if what else ''}")
        time.sleep(0.02)


def finish(process: subprocess.Popen, timeout: float = 120.0) -> tuple[int, str]:
    """Wait for the process; its exit status and stderr (killed if it overstays)."""
    try:
        _, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        _, err = process.communicate()
        raise AssertionError(f"process did not finish in {timeout} s; stderr:\n{err}") from None
    return process.returncode, err


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
