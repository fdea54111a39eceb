"""Safety below the policy: every command a robot gets has passed through here.

`SafeDevice(device, limits, box, watchdog_cycles, dt)` is a `Device` wrapping a `Device`:

- Every command is made finite (NaN and +-inf entries become 0, counted in `nonfinite`),
  clipped to the device's command range and to `SafetyLimits.max_velocity`, and its change from
  the previous command is clipped to ``max_acceleration * dt`` (`SafetyLimits.limit`). After a
  stop the previous command is zero. So for *any* sequence of actions the commands that reach
  the device obey ``|v| <= max_velocity`` and ``|v_t - v_{t-1}| <= max_acceleration * dt``
  (a hypothesis property test: tests/test_robot_safety.py).
- With a `WorkspaceBox`, a command whose predicted position after one cycle (``box.predict``:
  for arms the tool position from the joint velocities; by default ``position + v dt``) leaves
  the box is cut back along the way to the slowest command the acceleration limit allows,
  and, if even that leaves the box, replaced by a stop (zero; `box_stops` counts them: here the
  box wins over the acceleration limit, a stop being the safe side). Starting inside, predicted
  positions never leave the box (property-tested); starting outside, only motion that brings
  the position closer to the box is let through.
- A `Watchdog` thread stops the device when no command came within ``watchdog_cycles * dt``
  (2 cycles, issue 8; or `watchdog_timeout`); it rests after a stop and during `reset`, and the
  next command re-arms it.
  `watchdog_stops` counts its stops.
- Any exception raised by the wrapped device's connect / read / command / reset, including a
  KeyboardInterrupt arriving during the call, stops the device (best effort) and is re-raised;
  so does any exception out of `command` itself, however early (a command of the wrong shape
  is a ValueError after the stop; a value no float holds, such as the int 10**400, counts as
  non-finite, like NaN).
  `close()` stops the watchdog and closes (so stops) the device; it is idempotent.

Stops go through a lock shared with `command`, so a watchdog stop and a command never
interleave inside the device.

What is tested (tests/test_robot_safety.py): the limits as properties over arbitrary action
sequences (NaN, inf, 1e300, lengths 1..200), the box with a point device that integrates its
commands exactly, the watchdog with a real thread at dt = 20 ms against a recording device
double, stops on exceptions and KeyboardInterrupt, close. Not tested here: a physical robot's
own stopping distance (a robot does not stop within one cycle; choose the box with a margin).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from mintime.robots.device import Device, RobotState, check_velocity

log = logging.getLogger(__name__)
T = TypeVar("T")

#: The watchdog stops the robot when no command came within this many cycles (issue 8).
WATCHDOG_CYCLES = 2
#: Bisection steps of the workspace box's cut-back (2^-20 of the command's length).
BOX_BISECTIONS = 20


class SafetyLimits:
    """Velocity and acceleration limits of a command cycle of `dt` seconds.

    `max_velocity` and `max_acceleration` are scalars or one value per command dimension, in
    the device's units (rad/s and rad/s^2, mm/s and mm/s^2); `max_acceleration` may be inf.
    """

    def __init__(self, max_velocity: Any, max_acceleration: Any, dt: float) -> None:
        self.max_velocity = np.asarray(max_velocity, dtype=np.float64)
        self.max_acceleration = np.asarray(max_acceleration, dtype=np.float64)
        if not (np.all(self.max_velocity > 0) and np.all(np.isfinite(self.max_velocity))):
            raise ValueError(f"max_velocity must be positive and finite, got {max_velocity!r}")
        if not np.all(self.max_acceleration > 0):
            raise ValueError(f"max_acceleration must be positive, got {max_acceleration!r}")
        if not (isinstance(dt, int | float) and dt > 0 and np.isfinite(dt)):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        self.dt = float(dt)
        self.max_step = self.max_acceleration * self.dt

    def __repr__(self) -> str:
        return (f"SafetyLimits(max_velocity={self.max_velocity.tolist()}, "
                f"max_acceleration={self.max_acceleration.tolist()}, dt={self.dt})")

    def limit(self, command: Any, previous: Any) -> np.ndarray:
        """`command` made finite (non-finite -> 0), clipped to +-max_velocity, then to within
        max_acceleration * dt of `previous` (itself made finite and clipped to +-max_velocity
        first). The result obeys both limits: clipping a value inside the velocity box to the
        acceleration interval around a point inside it stays inside it."""
        return self._limit(command, previous, -self.max_velocity, self.max_velocity)

    def _limit(self, command: Any, previous: Any, low: np.ndarray,
               high: np.ndarray) -> np.ndarray:
        c = finite(command)
        p = np.clip(finite(previous), low, high)
        c = np.clip(c, low, high)
        return np.clip(c, p - self.max_step, p + self.max_step)


def finite(values: Any) -> np.ndarray:
    """A float64 copy of `values` with NaN and +-inf entries set to 0."""
    v = np.array(values, dtype=np.float64)
    v[~np.isfinite(v)] = 0.0
    return v


def _default_predict(state: RobotState, velocity: np.ndarray, dt: float) -> np.ndarray:
    return state.position + velocity * dt


class WorkspaceBox:
    """An axis-aligned box [low, high] the tool must stay in (metres, or the units of
    `predict`'s result).

    `predict(state, velocity, dt) -> xyz`: where a velocity command held for `dt` takes the
    tool (arms: forward kinematics of ``position + velocity dt``). By default
    ``state.position + velocity * dt`` (a device whose position is Cartesian).
    """

    def __init__(self, low: Any, high: Any,
                 predict: Callable[[RobotState, np.ndarray, float], np.ndarray] | None = None
                 ) -> None:
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        if self.low.shape != self.high.shape or not np.all(self.low < self.high):
            raise ValueError(f"a workspace box needs low < high of one shape, got {low!r} "
                             f"and {high!r}")
        self.predict = predict or _default_predict

    def __repr__(self) -> str:
        return f"WorkspaceBox(low={self.low.tolist()}, high={self.high.tolist()})"

    def contains(self, xyz: Any) -> bool:
        xyz = np.asarray(xyz, dtype=np.float64)
        return bool(np.all(xyz >= self.low) and np.all(xyz <= self.high))

    def excess(self, xyz: Any) -> float:
        """How far `xyz` lies outside the box (0 inside)."""
        xyz = np.asarray(xyz, dtype=np.float64)
        out = np.maximum(self.low - xyz, 0.0) + np.maximum(xyz - self.high, 0.0)
        return float(np.linalg.norm(out))

    def allows(self, state: RobotState, velocity: np.ndarray, dt: float) -> bool:
        """Whether the command keeps the tool in the box, or (from outside) brings it closer."""
        after = self.predict(state, velocity, dt)
        if not np.all(np.isfinite(after)):
            return False
        if self.contains(after):
            return True
        now = self.predict(state, np.zeros_like(velocity), dt)
        return self.excess(after) < self.excess(now)

    def restrict(self, state: RobotState, velocity: np.ndarray, dt: float,
                 slowest: np.ndarray) -> np.ndarray | None:
        """`velocity` if the box allows it; else the allowed command closest to it on the way
        from `slowest` (the gentlest command the acceleration limit allows) to it; None when
        not even `slowest` is allowed (then the caller stops)."""
        if self.allows(state, velocity, dt):
            return velocity
        if not self.allows(state, slowest, dt):
            return None
        good, bad = 0.0, 1.0
        for _ in range(BOX_BISECTIONS):
            mid = 0.5 * (good + bad)
            if self.allows(state, slowest + mid * (velocity - slowest), dt):
                good = mid
            else:
                bad = mid
        return slowest + good * (velocity - slowest)


class Watchdog:
    """A daemon thread that calls `on_timeout()` when `kick()` was not called within `timeout`
    seconds. It is armed by `kick()`, fires once per silence (then waits for the next kick),
    and `pause()` disarms it. `fired` counts the calls."""

    def __init__(self, timeout: float, on_timeout: Callable[[], None],
                 name: str = "watchdog") -> None:
        if not timeout > 0:
            raise ValueError(f"the watchdog timeout must be positive, got {timeout!r}")
        self.timeout = float(timeout)
        self.on_timeout = on_timeout
        self.name = name
        self.fired = 0
        self.error: BaseException | None = None
        self._cond = threading.Condition()
        self._armed = False
        self._closed = False
        self._last = 0.0
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        with self._cond:
            if self._thread is None and not self._closed:
                self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
                self._thread.start()

    def kick(self) -> None:
        """A command went out: the next timeout is `timeout` from now (starts the thread)."""
        if self._thread is None:
            self.start()
        with self._cond:
            self._last = time.monotonic()
            if not self._armed:
                self._armed = True
                self._cond.notify_all()

    def pause(self) -> None:
        """Disarm until the next kick (a blocking reset, a pause between episodes)."""
        with self._cond:
            self._armed = False

    def overdue(self) -> bool:
        """Armed, and no kick within the timeout."""
        with self._cond:
            return self._armed and time.monotonic() - self._last >= self.timeout

    def _run(self) -> None:
        with self._cond:
            while not self._closed:
                if not self._armed:
                    self._cond.wait()
                    continue
                remaining = self._last + self.timeout - time.monotonic()
                if remaining > 0:
                    self._cond.wait(remaining)
                    continue
                self._armed = False
                self.fired += 1
                self._cond.release()
                try:
                    self.on_timeout()
                except BaseException as error:  # keep watching; the owner can read .error
                    self.error = error
                    log.warning("%s: stopping the robot failed: %r", self.name, error)
                finally:
                    self._cond.acquire()

    def close(self) -> None:
        """Stop the thread (joined); idempotent."""
        with self._cond:
            self._closed = True
            self._armed = False
            self._cond.notify_all()
            thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)


class SafeDevice:
    """A Device that limits, watches and stops the device it wraps (see the module docstring).

    `limits`: None clips to the device's command range only (commands still made finite).
    `dt`: the command period in seconds (default ``limits.dt``); the watchdog's timeout is
    ``watchdog_cycles * dt``, or `watchdog_timeout` seconds when given (with an action repeat,
    RobotTask uses 2 *steps*: the silence between two steps is the agent's, and it spans a whole
    step's frame wait and policy; ``watchdog_cycles=0``: no watchdog; simulated devices in
    non-real-time runs use none, since a stop from a thread would make them irreproducible).
    Counters: `commands`, `nonfinite`, `box_stops`, `watchdog_stops`.
    """

    def __init__(self, device: Device, limits: SafetyLimits | None = None,
                 box: WorkspaceBox | None = None, watchdog_cycles: int = WATCHDOG_CYCLES,
                 dt: float | None = None, *, watchdog_timeout: float | None = None) -> None:
        self.device = device
        self.limits = limits
        self.box = box
        self.name = device.name
        self.action_low = np.asarray(device.action_low, dtype=np.float64)
        self.action_high = np.asarray(device.action_high, dtype=np.float64)
        if not (np.all(self.action_low <= 0) and np.all(self.action_high >= 0)):
            raise ValueError(f"{self.name}: the command range must contain zero (a stop), got "
                             f"{self.action_low} .. {self.action_high}")
        self.dt = float(dt) if dt is not None else (limits.dt if limits is not None else None)
        if limits is not None and self.dt is not None and abs(self.dt - limits.dt) > 1e-12:
            raise ValueError(f"SafeDevice dt {self.dt} differs from the limits' dt {limits.dt}")
        if ((watchdog_cycles and watchdog_timeout is None) or box is not None) and self.dt is None:
            raise ValueError("SafeDevice needs dt (the command period) for a watchdog or a box")
        self._low, self._high = self.action_low, self.action_high
        if limits is not None:
            self._low = np.maximum(self._low, -limits.max_velocity)
            self._high = np.minimum(self._high, limits.max_velocity)
        self.previous = np.zeros_like(self.action_low)
        self.state: RobotState | None = None
        self.commands = 0
        self.nonfinite = 0
        self.box_stops = 0
        self.watchdog_stops = 0
        self._lock = threading.RLock()
        self._closed = False
        self.watchdog: Watchdog | None = None
        if watchdog_cycles:
            timeout = watchdog_timeout
            if timeout is None:
                assert self.dt is not None
                timeout = watchdog_cycles * self.dt
            self.watchdog = Watchdog(timeout, self._on_watchdog, name=f"{self.name} watchdog")

    # -- the Device interface --------------------------------------------------------------------
    def connect(self) -> None:
        self._guarded(self.device.connect)

    def read(self) -> RobotState:
        self.state = self._guarded(self.device.read)
        return self.state

    def command(self, velocity: Any) -> None:
        """Send the limited command (see the module docstring) and kick the watchdog. Any
        exception on the way out, however early (a value no float holds, a wrong shape, a
        KeyboardInterrupt), stops the device first."""
        try:
            try:
                v = np.asarray(velocity, dtype=np.float64)
            except (TypeError, ValueError, OverflowError):  # e.g. 10**400: not a number here
                v = np.full(self.action_low.shape, np.nan)
            if v.shape != self.action_low.shape:
                check_velocity(self, v)  # a ValueError: a caller's bug; the device stops
            with self._lock:
                if not np.all(np.isfinite(v)):
                    self.nonfinite += 1
                safe = self._limited(v)
                if self.box is not None:
                    safe = self._boxed(safe)
                self.device.command(safe)
                self.previous = safe
                self.commands += 1
                if self.watchdog is not None:
                    self.watchdog.kick()
        except BaseException:
            self._emergency_stop()
            raise

    def stop(self) -> None:
        """Stop now; the watchdog rests until the next command."""
        self.pause_watchdog()
        with self._lock:
            self.previous = np.zeros_like(self.action_low)
            self.device.stop()

    def reset(self, rng: np.random.Generator) -> None:
        """Pause the watchdog, stop, run the device's blocking reset (it ends stopped)."""
        self.pause_watchdog()
        with self._lock:
            self.previous = np.zeros_like(self.action_low)
        self._guarded(self.device.stop)
        self._guarded(self.device.reset, rng)

    def unsafe(self, state: RobotState) -> str | None:
        return self.device.unsafe(state)

    def close(self) -> None:
        """Stop the watchdog, then close (stop and disconnect) the device; idempotent."""
        if self._closed:
            return
        self._closed = True
        if self.watchdog is not None:
            self.watchdog.close()
        with self._lock:
            try:
                self.device.close()
            except BaseException:
                self._emergency_stop()
                raise

    # -- the rest --------------------------------------------------------------------------------
    def pause_watchdog(self) -> None:
        """Disarm the watchdog until the next command (e.g. while the robot waits on purpose)."""
        if self.watchdog is not None:
            self.watchdog.pause()

    def _limited(self, v: np.ndarray) -> np.ndarray:
        if self.limits is not None:
            return self.limits._limit(v, self.previous, self._low, self._high)
        return np.clip(finite(v), self._low, self._high)

    def _boxed(self, v: np.ndarray) -> np.ndarray:
        assert self.box is not None and self.dt is not None
        state = self.device.read()
        self.state = state
        if self.limits is not None:
            step = self.limits.max_step
            slowest = np.clip(np.zeros_like(v), self.previous - step, self.previous + step)
        else:
            slowest = np.zeros_like(v)
        allowed = self.box.restrict(state, v, self.dt, slowest)
        if allowed is None:
            self.box_stops += 1
            return np.zeros_like(v)
        return allowed

    def _guarded(self, call: Callable[..., T], *args: Any) -> T:
        try:
            return call(*args)
        except BaseException:
            self._emergency_stop()
            raise

    def _emergency_stop(self) -> None:
        """Stop after a failure; a failing stop is logged, the original error is what counts."""
        self.pause_watchdog()
        try:
            with self._lock:
                self.previous = np.zeros_like(self.action_low)
                self.device.stop()
        except BaseException as error:
            log.error("%s: stopping the robot after an error failed: %r", self.name, error)

    def _on_watchdog(self) -> None:
        with self._lock:
            # A command may have come in while the watchdog decided: then it is not overdue.
            if self.watchdog is not None and self.watchdog._armed:
                return
            self.previous = np.zeros_like(self.action_low)
            self.watchdog_stops += 1
            self.device.stop()
            log.warning("%s: no command within %.0f ms: stopped", self.name,
                        1e3 * self.watchdog.timeout if self.watchdog else 0.0)
