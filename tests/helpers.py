"""The tests' shared helpers, one place each: the fast dot-reacher training flags, real
`mintime` processes (spawn, wait, finish, a free port), reading what a run directory holds (CSV
rows, a tree's digest), and random policies (actions, the first hit, the initial policy's
returns that the learning tests beat)."""

from __future__ import annotations

import csv
import hashlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

# -- flags ----------------------------------------------------------------------------------
# A small, fast run: dot-reacher with a large goal region and a short time limit has many task
# episodes (and timeouts). A test that needs another value appends its flag (the last wins).
FAST = ["--env", "dot-reacher-easy", "--env-kwargs", "pos_tolerance:0.5", "vel_tolerance:0.3",
        "--time-limit", "20", "--hidden", "16,16", "--warmup", "100", "--batch-size", "32",
        "--threads", "1", "--quiet"]


#: The shared token of the remote tests (a real one needs 16 non-whitespace characters).
TOKEN = "test-token-0123456789"


# -- processes ------------------------------------------------------------------------------
def spawn(*args: str, stdout: bool = False) -> subprocess.Popen:
    """`python -m mintime ARGS...` in its own process; stderr kept for the assertions, stdout
    too where `stdout` (else discarded)."""
    env = {**os.environ, "PYTHONHASHSEED": "0", "OMP_NUM_THREADS": "1"}
    env.pop("MINTIME_TOKEN", None)
    return subprocess.Popen([sys.executable, "-m", "mintime", *args], env=env,
                            stdout=subprocess.PIPE if stdout else subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def wait_for(predicate: Callable[[], bool], timeout: float = 120.0, what: str = "",
             process: subprocess.Popen | None = None) -> bool:
    """Poll until `predicate()` holds (True); an AssertionError after `timeout` seconds, or as
    soon as `process` (one that must keep running meanwhile) has ended, with its stderr."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if process is not None and process.poll() is not None:
            raise AssertionError(f"the process ended first (exit {process.returncode}):\n"
                                 f"{process.stderr.read() if process.stderr else ''}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting{' for ' + what if what else ''}")
        time.sleep(0.02)
    return True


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
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def one_line_error(capsys) -> str:
    """What the command wrote to stderr, asserted to be one line (how the CLI reports an error
    the user can fix)."""
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


# -- run directories ------------------------------------------------------------------------
# The columns that measure wall-clock time: the only ones two identical runs may differ in.
CLOCK_COLUMNS = ("wall_time", "steps_per_second", "updates_per_second")


def read_rows(path: Path) -> list[dict[str, str]]:
    """A CSV file's rows, each a mapping of column to text (read with the standard library, not
    with mintime's own reader, so that the tests check what it writes)."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def without_clock(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """The rows without their wall-clock columns."""
    return [{k: v for k, v in r.items() if k not in CLOCK_COLUMNS} for r in rows]


def tree_digest(folder: Path) -> dict[str, str]:
    """Each file below `folder` (relative path) with the SHA-256 of its bytes."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


# -- policies -------------------------------------------------------------------------------
def random_actions(n: int, dim: int = 2, seed: int = 0) -> np.ndarray:
    """`n` actions drawn uniformly from [-1, 1]^dim, float32, the same for the same seed."""
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, dim)).astype(np.float32)


def first_hit(env, steps: int, seed: int) -> int | None:
    """The env step at which a uniform random policy first reaches the goal (timeouts reset,
    keeping the goal), or None within `steps`."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for step in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        if terminated:
            return step
        if truncated:
            env.reset()
    return None


def initial_policy_returns(steps: int = 12000, time_limit: int = 50, reset_penalty: int = 20,
                           seed: int = 1) -> list[float]:
    """The task-episode returns of the initial policy tanh(N(0, I)) on dot-reacher-easy over a
    budget of `steps` (each timeout charged its reset penalty): what the learning tests beat."""
    import mintime

    env = mintime.make("dot-reacher-easy", time_limit=time_limit, reset_penalty=reset_penalty,
                       seed=seed)
    env.reset()
    rng = np.random.default_rng(seed)
    returns, step = [], 0
    while step < steps:
        _, _, terminated, truncated, info = env.step(np.tanh(rng.standard_normal(2)))
        step += 1 + reset_penalty * info["timeout"]
        if terminated:
            returns.append(info["task_episode"]["return"])
        if terminated or truncated:
            env.reset()
    return returns
