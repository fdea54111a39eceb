"""The safety layer (mintime.robots.safety): limits as properties over arbitrary action
sequences (hypothesis), the workspace box on a point device that integrates its commands
exactly, the watchdog with a real thread at dt = 20 ms, stops on errors and on close."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mintime.robots.device import RobotState
from mintime.robots.safety import SafeDevice, SafetyLimits, Watchdog, WorkspaceBox

DT = 0.02
SETTINGS = settings(max_examples=100, deadline=None)


class RecordingDevice:
    """A 3-D point that moves by `velocity * dt` on each command and records every call."""

    name = "recorder"

    def __init__(self, low: Any = -3.0, high: Any = 3.0, dt: float = DT,
                 start: Any = (0.0, 0.0, 0.0)) -> None:
        self.action_low = np.broadcast_to(np.asarray(low, dtype=float), (3,)).copy()
        self.action_high = np.broadcast_to(np.asarray(high, dtype=float), (3,)).copy()
        self.dt = dt
        self.position = np.array(start, dtype=float)
        self.velocity = np.zeros(3)
        self.calls: list[tuple[str, Any]] = []
        self.stop_times: list[float] = []
        self.fail: dict[str, BaseException] = {}
        self.closed = 0

    def _maybe_fail(self, name: str) -> None:
        if name in self.fail:
            raise self.fail[name]

    def connect(self) -> None:
        self._maybe_fail("connect")

    def read(self) -> RobotState:
        self._maybe_fail("read")
        return RobotState(self.position.copy(), self.velocity.copy(), time.monotonic())

    def command(self, velocity: np.ndarray) -> None:
        self._maybe_fail("command")
        self.calls.append(("command", np.array(velocity)))
        self.velocity = np.array(velocity)
        self.position = self.position + self.velocity * self.dt

    def stop(self) -> None:
        self.calls.append(("stop", None))
        self.stop_times.append(time.monotonic())
        self.velocity = np.zeros(3)
        self._maybe_fail("stop")

    def reset(self, rng: np.random.Generator) -> None:
        self._maybe_fail("reset")
        self.calls.append(("reset", None))

    def unsafe(self, state: RobotState) -> str | None:
        return None

    def close(self) -> None:
        self.closed += 1
        self.stop()

    def commands(self) -> list[np.ndarray]:
        return [v for name, v in self.calls if name == "command"]


# (No subnormals: the training tests turn on torch.set_flush_denormal, process-wide, and
# hypothesis refuses to draw them then. 5e-324 and friends still come from sampled_from.)
WILD = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=False),
    st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0, 5e-324]),
    st.floats(-5.0, 5.0, allow_subnormal=False),
)
ACTION = st.lists(WILD, min_size=3, max_size=3)
# A step is an action, or now and then a stop.
STEPS = st.lists(st.one_of(ACTION, ACTION, ACTION, st.just("stop")), min_size=1, max_size=200)

MAX_VELOCITY = np.array([1.0, 2.5, 0.5])
MAX_ACCELERATION = np.array([10.0, 5.0, 100.0])


def check_limits(device: RecordingDevice, limits: SafetyLimits,
                 exempt: set[int] = frozenset()) -> None:
    """Every command within max_velocity (and the device's range), and within
    max_acceleration * dt of the one before (zero after a stop)."""
    previous = np.zeros(3)
    bound = np.minimum(limits.max_velocity, device.action_high)
    n = 0
    for name, v in device.calls:
        if name != "command":
            previous = np.zeros(3)
            continue
        assert np.all(np.isfinite(v))
        assert np.all(np.abs(v) <= bound + 1e-12), v
        if n not in exempt:
            assert np.all(np.abs(v - previous) <= limits.max_acceleration * limits.dt + 1e-9), \
                (v, previous)
        previous = v
        n += 1


@SETTINGS
@given(STEPS)
def test_commands_obey_the_limits_for_any_actions(steps: list[Any]) -> None:
    device = RecordingDevice(low=-2.0, high=2.0)
    limits = SafetyLimits(MAX_VELOCITY, MAX_ACCELERATION, DT)
    safe = SafeDevice(device, limits, watchdog_cycles=0)
    for step in steps:
        if step == "stop":
            safe.stop()
        else:
            safe.command(np.array(step))
    check_limits(device, limits)
    wild = sum(1 for s in steps if s != "stop" and not np.all(np.isfinite(s)))
    assert safe.nonfinite == wild
    assert safe.commands == len(device.commands())


@SETTINGS
@given(st.lists(ACTION, min_size=1, max_size=200),
       st.lists(st.floats(0.05, 0.95, allow_subnormal=False), min_size=3, max_size=3))
def test_the_box_keeps_the_point_inside(actions: list[Any], start: list[float]) -> None:
    """Starting inside, the positions the box predicts (here: exactly where the point goes)
    never leave it; the velocity limit holds throughout, the acceleration limit except where
    the box had to stop the point (counted in box_stops)."""
    low, high = np.array([-0.2, -0.1, 0.0]), np.array([0.2, 0.1, 0.3])
    begin = low + np.asarray(start) * (high - low)
    device = RecordingDevice(start=begin)
    limits = SafetyLimits(1.0, 20.0, DT)
    safe = SafeDevice(device, limits, box=WorkspaceBox(low, high), watchdog_cycles=0)
    exempt = set()
    for n, action in enumerate(actions):
        stops = safe.box_stops
        safe.command(np.array(action))
        if safe.box_stops > stops:
            exempt.add(n)
            assert np.all(device.commands()[-1] == 0.0)
        assert np.all(device.position >= low - 1e-12) and np.all(device.position <= high + 1e-12)
    check_limits(device, limits, exempt)


def test_the_box_cuts_a_command_back_and_lets_an_outside_point_return() -> None:
    low, high = np.zeros(3), np.ones(3)
    device = RecordingDevice(start=(0.5, 0.5, 0.99))
    safe = SafeDevice(device, None, box=WorkspaceBox(low, high), watchdog_cycles=0, dt=DT)
    safe.command(np.array([0.0, 0.0, 2.0]))  # 4 cm up, 1 cm of room: cut back to 0.5 m/s
    assert device.position[2] == pytest.approx(1.0, abs=1e-5) and device.position[2] <= 1.0
    assert device.commands()[-1][2] == pytest.approx(0.5, abs=1e-5)
    assert safe.box_stops == 0
    outside = RecordingDevice(start=(0.5, 0.5, 1.2))
    safe = SafeDevice(outside, None, box=WorkspaceBox(low, high), watchdog_cycles=0, dt=DT)
    safe.command(np.array([0.0, 0.0, 1.0]))  # further out: refused
    assert np.all(outside.commands()[-1] == 0.0) and safe.box_stops == 1
    safe.command(np.array([0.0, 0.0, -1.0]))  # back towards the box: let through
    assert outside.commands()[-1][2] == -1.0 and outside.position[2] < 1.2


def test_the_box_uses_the_predict_hook() -> None:
    """An arm's hook maps joint velocities to the tool's next position."""
    seen = []

    def predict(state: RobotState, velocity: np.ndarray, dt: float) -> np.ndarray:
        seen.append(velocity.copy())
        return np.array([state.position[0] + 10.0 * velocity[0] * dt, 0.0, 0.0])

    device = RecordingDevice()
    safe = SafeDevice(device, None, box=WorkspaceBox([-1, -1, -1], [0.1, 1, 1], predict),
                      watchdog_cycles=0, dt=DT)
    safe.command(np.array([1.0, 0.0, 0.0]))  # the hook says 0.2: cut back to 0.5
    assert device.commands()[-1][0] == pytest.approx(0.5, abs=1e-5)
    assert seen


def test_limits_validate_and_make_commands_finite() -> None:
    limits = SafetyLimits(1.0, 10.0, 0.1)
    out = limits.limit([np.nan, np.inf, -1e300], [0.0, 0.0, 0.0])
    assert out.tolist() == [0.0, 0.0, -1.0]
    assert limits.limit([1.0, 1.0, 1.0], [0.0, 0.5, 1.0]).tolist() == [1.0, 1.0, 1.0]
    assert limits.limit([1.0], [-1.0]).tolist() == [0.0]
    assert SafetyLimits(1.0, np.inf, 0.1).limit([5.0], [-1.0]).tolist() == [1.0]
    for bad in ((0.0, 1.0, 0.1), (1.0, -1.0, 0.1), (1.0, 1.0, 0.0), (np.inf, 1.0, 0.1)):
        with pytest.raises(ValueError):
            SafetyLimits(*bad)
    with pytest.raises(ValueError, match="shape"):
        SafeDevice(RecordingDevice(), watchdog_cycles=0).command([1.0, 2.0])
    with pytest.raises(ValueError, match="dt"):
        SafeDevice(RecordingDevice())  # a watchdog needs the period


def test_the_watchdog_stops_a_silent_device() -> None:
    """dt = 20 ms, 2 cycles: commands every 10 ms keep it quiet; 150 ms of silence give one
    stop, between 40 ms and ~100 ms after the last command; the next command re-arms it."""
    device = RecordingDevice()
    safe = SafeDevice(device, SafetyLimits(1.0, 100.0, DT), dt=DT)
    try:
        for _ in range(20):
            safe.command(np.full(3, 0.5))
            time.sleep(0.01)
        assert safe.watchdog_stops == 0 and not device.stop_times
        safe.command(np.full(3, 0.5))
        last = time.monotonic()
        time.sleep(0.15)
        assert safe.watchdog_stops == 1 and len(device.stop_times) == 1
        delay = device.stop_times[0] - last
        assert 0.04 <= delay < 0.1, delay
        assert np.all(safe.previous == 0.0)  # the next command ramps up from a stop
        safe.command(np.full(3, 0.5))
        time.sleep(0.1)
        assert safe.watchdog_stops == 2
        # A reset pauses it: a long blocking reset is not a silence.
        safe.command(np.full(3, 0.5))
        safe.reset(np.random.default_rng(0))
        stops = len(device.stop_times)
        time.sleep(0.1)
        assert safe.watchdog_stops == 2 and len(device.stop_times) == stops
    finally:
        watchdog = safe.watchdog
        safe.close()
    assert watchdog is not None and watchdog._thread is None


def test_watchdog_alone() -> None:
    fired = threading.Event()
    dog = Watchdog(0.03, fired.set)
    dog.kick()
    assert fired.wait(0.5) and dog.fired == 1
    fired.clear()
    dog.kick()
    dog.pause()
    assert not fired.wait(0.1)
    dog.close()
    dog.close()
    with pytest.raises(ValueError):
        Watchdog(0.0, fired.set)


@pytest.mark.parametrize("method", ["command", "read", "reset", "connect"])
@pytest.mark.parametrize("error", [RuntimeError("link down"), KeyboardInterrupt()])
def test_errors_from_the_device_stop_it(method: str, error: BaseException) -> None:
    device = RecordingDevice()
    device.fail[method] = error
    safe = SafeDevice(device, None, watchdog_cycles=0, dt=DT)
    call = {"command": lambda: safe.command(np.ones(3)), "read": safe.read,
            "reset": lambda: safe.reset(np.random.default_rng(0)), "connect": safe.connect}
    with pytest.raises(type(error)):
        call[method]()
    assert device.calls[-1] == ("stop", None)
    assert np.all(safe.previous == 0.0)


def test_a_failing_stop_does_not_hide_the_error() -> None:
    device = RecordingDevice()
    device.fail = {"command": RuntimeError("link down"), "stop": OSError("stop failed too")}
    safe = SafeDevice(device, None, watchdog_cycles=0, dt=DT)
    with pytest.raises(RuntimeError, match="link down"):
        safe.command(np.ones(3))
    assert device.stop_times


def test_close_stops_and_is_idempotent() -> None:
    device = RecordingDevice()
    safe = SafeDevice(device, SafetyLimits(1.0, 10.0, DT))
    safe.command(np.ones(3))
    safe.close()
    safe.close()
    assert device.closed == 1 and device.calls[-1] == ("stop", None)
    assert safe.unsafe(safe.read()) is None


class _Interrupting:
    """A number whose conversion to float is interrupted (Ctrl-C while the command is read)."""

    def __float__(self) -> float:
        raise KeyboardInterrupt


def test_every_exception_out_of_command_stops_the_device() -> None:
    """Issue 14: the conversion and the shape check ran before `command`'s try, so an int too
    large for a float (OverflowError), a wrong shape or an interrupt left the device moving."""
    device = RecordingDevice()
    safe = SafeDevice(device, SafetyLimits(1.0, 10.0, DT), watchdog_cycles=0, dt=DT)
    safe.command(np.ones(3))
    assert np.any(device.velocity != 0.0)
    # An int no float holds is a non-finite entry (as NaN is): made 0, counted, nothing raised.
    safe.command([10**400, 0.0, 0.0])
    assert safe.nonfinite == 1 and np.all(np.isfinite(device.commands()[-1]))
    assert abs(device.commands()[-1][0]) < 1.0  # slowing from 1 (the acceleration limit)
    for bad, error in (([1.0, 2.0], ValueError), (np.ones((3, 1)), ValueError),
                       ([_Interrupting()] * 3, KeyboardInterrupt)):
        safe.command(np.ones(3))
        assert device.calls[-1][0] == "command" and np.any(device.velocity != 0.0)
        with pytest.raises(error):
            safe.command(bad)
        assert device.calls[-1] == ("stop", None) and np.all(device.velocity == 0.0)
        assert np.all(safe.previous == 0.0)
