"""The real-time clock: a fixed control period, and an honest account of every late cycle.

The timing contract (after SenseAct): a task runs at a fixed period `dt`. Cycle k is scheduled
at `t0 + k * dt`; :meth:`Rate.wait_next` sleeps until shortly before that moment and then
busy-waits to it (`time.sleep` alone wakes up anywhere from 50 us to milliseconds late). A
cycle that starts more than `tolerance` (1 ms) after its scheduled time is an *over-run*: it is
counted, its lateness is kept, and it is reported (never silent).

After an over-run the schedule keeps its grid when the cycle is less than one period late (the
next cycle is simply shorter); when a whole period or more was missed, the grid is re-anchored
on the late start, so the loop never runs a burst of back-to-back cycles to "catch up" (on a
robot that would send a burst of actions).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

#: A cycle that starts later than this after its scheduled time is an over-run (issue 7).
OVERRUN_TOLERANCE = 0.001
#: How long before a cycle the loop stops sleeping and starts busy-waiting.
SPIN_SECONDS = 0.002
TIMING_COLUMNS = ("step", "scheduled", "actual", "latency")
#: SCHED_FIFO priority asked for the control thread (1..99; low: above every normal process,
#: below the kernel's own real-time threads).
REALTIME_PRIORITY = 10


def request_realtime_priority(priority: int = REALTIME_PRIORITY) -> str:
    """Run the calling thread under SCHED_FIFO, so that no ordinary process (a learner, a
    compiler, a browser) can delay a cycle's start; processes it starts later do not inherit
    it. Returns "fifo", or "normal" with the reason when the system does not allow it (it
    needs root or CAP_SYS_NICE / an rtprio limit): then the loop runs as before.

    On this project's 2-core VM it halved the over-runs in one comparison (async SAC learning
    next to it, dt 10 ms, 2,960 cycles: 6 against 12-22); the rest is the VM's own jitter (a
    bare spin loop sees gaps of 1-2.5 ms a few times in 10 s). See docs/realtime.md.
    """
    import os

    policy = getattr(os, "SCHED_FIFO", None)
    if policy is None:
        return "normal (no SCHED_FIFO on this system)"
    try:
        os.sched_setscheduler(0, policy | getattr(os, "SCHED_RESET_ON_FORK", 0),
                              os.sched_param(priority))
    except OSError as error:
        return f"normal ({error.strerror}: SCHED_FIFO needs root or an rtprio limit)"
    return "fifo"


def release_realtime_priority() -> None:
    """Back to the normal scheduler (at the end of a real-time run)."""
    import contextlib
    import os

    with contextlib.suppress(AttributeError, OSError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@dataclass(frozen=True)
class Tick:
    """One cycle's start: its index, scheduled and actual start (perf_counter seconds)."""

    index: int
    scheduled: float
    actual: float

    @property
    def lateness(self) -> float:
        return self.actual - self.scheduled


class Rate:
    """A fixed-period scheduler: ``wait_next()`` returns when the next cycle is due.

    >>> rate = Rate(0.01)
    >>> tick = rate.wait_next()   # the first cycle starts now
    >>> tick = rate.wait_next()   # ... and this one 10 ms after it
    """

    def __init__(self, dt: float, tolerance: float = OVERRUN_TOLERANCE,
                 spin: float = SPIN_SECONDS) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.dt = float(dt)
        self.tolerance = float(tolerance)
        self.spin = float(spin)
        self.overruns = 0
        self.cycles = 0
        self._next: float | None = None

    def restart(self) -> None:
        """The next cycle starts immediately and the grid is anchored there."""
        self._next = None

    def wait_next(self) -> Tick:
        now = time.perf_counter()
        if self._next is None:
            self._next = now
        target = self._next
        if now < target:
            if target - now > self.spin:
                time.sleep(target - now - self.spin)
            while (now := time.perf_counter()) < target:
                pass
        tick = Tick(self.cycles, target, now)
        self.cycles += 1
        if tick.lateness > self.tolerance:
            self.overruns += 1
        # Keep the grid unless a whole period was missed; then re-anchor (no catch-up burst).
        self._next = target + self.dt if now < target + self.dt else now + self.dt
        return tick


class TimingStats:
    """Cycle starts and latencies of one session, and their percentiles for the summary."""

    def __init__(self, dt: float | None, tolerance: float = OVERRUN_TOLERANCE) -> None:
        self.dt = dt
        self.tolerance = tolerance
        self.actual: list[float] = []
        self.lateness: list[float] = []
        self.latency: list[float] = []

    def add(self, tick: Tick, latency: float) -> None:
        self.actual.append(tick.actual)
        self.lateness.append(tick.lateness)
        self.latency.append(latency)

    def summary(self) -> dict[str, Any]:
        """Cycle time (between consecutive cycle starts), lateness and latency percentiles
        (seconds), and the over-runs (cycles that started more than `tolerance` late)."""
        lateness = np.asarray(self.lateness)
        cycle = np.diff(np.asarray(self.actual))
        latency = np.asarray(self.latency)

        def pct(values: np.ndarray, q: float) -> float | None:
            return float(np.percentile(values, q)) if values.size else None

        overruns = int((lateness > self.tolerance).sum()) if self.dt is not None else 0
        return {
            "dt": self.dt,
            "cycles": int(lateness.size),
            "cycle_time_p50": pct(cycle, 50), "cycle_time_p99": pct(cycle, 99),
            "cycle_time_max": float(cycle.max()) if cycle.size else None,
            "lateness_p99": pct(lateness, 99),
            "lateness_max": float(lateness.max()) if lateness.size else None,
            "latency_p50": pct(latency, 50), "latency_p99": pct(latency, 99),
            "overruns": overruns,
            "overrun_fraction": overruns / lateness.size if lateness.size else 0.0,
            "overrun_tolerance": self.tolerance,
        }


class Pacer:
    """The real-time side of a control loop: the fixed-period clock (`--realtime`, `dt`), the
    measurement of every cycle, the over-run reports and the scheduler.

    With `clock` False (no `--realtime`, or a robot task that paces its own command cycles)
    cycles start when the previous one ends and are only measured, never delayed.
    """

    def __init__(self, dt: float, clock: bool, realtime_priority: bool) -> None:
        self.dt = dt
        self.rate = Rate(dt) if clock else None
        self.timing = TimingStats(dt if clock else None)
        self.realtime_priority = realtime_priority
        self.scheduler = "normal"  # the control thread's: "fifo" with the realtime priority
        self.cycles = 0
        self._last_report = -float("inf")

    def begin(self, paced: bool) -> None:
        """Before the first cycle. `paced`: a clock runs (this one or the task's own)."""
        if not paced:
            return
        if self.rate is not None:
            self.rate.restart()  # a resumed run's clock starts on its first cycle
        # A full garbage collection walks every object (torch's and gymnasium's modules
        # included: tens of ms). Objects alive now are frozen out of it, so a collection in
        # the loop only walks what the loop allocated.
        import gc

        gc.collect()
        gc.freeze()
        if self.realtime_priority:
            self.scheduler = request_realtime_priority()

    def end(self) -> None:
        if self.scheduler == "fifo":
            release_realtime_priority()

    def next_tick(self) -> Tick:
        """Wait for the next cycle's start (with the clock), or start it now."""
        self.cycles += 1
        if self.rate is not None:
            return self.rate.wait_next()
        now = time.perf_counter()
        return Tick(self.cycles - 1, now, now)

    def record(self, tick: Tick, latency: float, step: int) -> None:
        """Count the cycle; an over-run is reported on stderr, at most once a second so that
        a slow machine does not flood the terminal."""
        self.timing.add(tick, latency)
        if self.rate is None or tick.lateness <= self.rate.tolerance:
            return
        now = time.perf_counter()
        if now - self._last_report >= 1.0:
            import sys

            self._last_report = now
            print(f"over-run: cycle at step {step:,} started {tick.lateness * 1e3:.1f} ms late "
                  f"(dt {self.dt * 1e3:g} ms; {self.rate.overruns} over-run(s) so far)",
                  file=sys.stderr)

    def summary(self) -> dict[str, Any]:
        """This session's timing (since the start or the resume) and the scheduler."""
        return {**self.timing.summary(), "scheduler": self.scheduler}
