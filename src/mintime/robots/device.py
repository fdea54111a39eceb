"""The device contract: what a robot driver (a SenseAct-style *communicator*) provides.

A `Device` talks to one robot and knows nothing of learning: it reads the robot's state,
sends velocity commands, stops, runs a blocking reset manoeuvre and says when the robot is in
an unsafe condition. The task (`mintime.robots.task.RobotTask`) and the safety layer
(`mintime.robots.safety.SafeDevice`) are built on it; each robot module (create2, ur5, franka,
vector) provides a real device on the robot's SDK or protocol and a simulated one.

The contract:

- ``connect()`` opens the connection; a robot that cannot be reached raises a `UserError` with
  one clear line (the CLI prints it and exits 2). `RobotTask` calls it once, in its constructor.
- ``read() -> RobotState``: the newest state (position, velocity, `time.monotonic()` of the
  reading, flags such as wheel_drop, cliff, battery, protective_stop, tcp).
- ``command(velocity)``: a non-blocking velocity command in device units (rad/s, mm/s), one
  entry per dimension of ``action_low`` / ``action_high``. Commands reach the device through
  `SafeDevice`, which has clipped them to the limits and made them finite.
- ``stop()``: zero velocity now; safe to call at any time, from any thread, any number of times.
- ``reset(rng)``: blocking; the home posture or a randomised reset manoeuvre drawn from `rng`;
  it ends with the robot stopped.
- ``unsafe(state) -> str | None``: a reason to stop now (wheel drop, cliff, protective stop),
  or None. The task stops the device and raises `RobotSafetyStop` when it fires.
- ``close()``: stop, then disconnect; idempotent.

Simulated devices integrate their own state by a *simulated* time step (their ``dt`` per
command cycle), so runs on them are faster than real time and reproducible from a seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass
class RobotState:
    """One reading of a robot.

    `position` and `velocity` (float64, the same length) are the proprioceptive part of the
    observation: joint angles (rad) and velocities for arms; wheel encoder distances or
    odometry for mobile bases. `time` is the `time.monotonic()` of the reading. `flags` holds
    whatever else the device reports (wheel_drop, cliff, battery 0..1, charging,
    protective_stop, tcp xyz in metres, ...).
    """

    position: np.ndarray
    velocity: np.ndarray
    time: float
    flags: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.position = np.asarray(self.position, dtype=np.float64)
        self.velocity = np.asarray(self.velocity, dtype=np.float64)
        if self.position.shape != self.velocity.shape or self.position.ndim != 1:
            raise ValueError(f"position and velocity must be vectors of one length, got "
                             f"{self.position.shape} and {self.velocity.shape}")


@runtime_checkable
class Device(Protocol):
    """A robot driver: see the module docstring for the contract of each method."""

    name: str
    #: The command range per dimension, in device units (rad/s, mm/s).
    action_low: np.ndarray
    action_high: np.ndarray

    def connect(self) -> None: ...

    def read(self) -> RobotState: ...

    def command(self, velocity: np.ndarray) -> None: ...

    def stop(self) -> None: ...

    def reset(self, rng: np.random.Generator) -> None: ...

    def unsafe(self, state: RobotState) -> str | None: ...

    def close(self) -> None: ...


class RobotSafetyStop(RuntimeError):
    """The robot reported an unsafe condition (`Device.unsafe`); it has been stopped.

    `reason` is the device's reason; `info` the step's info dict (with ``info["unsafe"]``),
    when a step raised it. The training loop should end cleanly (or wait for a person) rather
    than carry on: the robot needs attention before the next `reset`.
    """

    def __init__(self, reason: str, info: dict[str, Any] | None = None) -> None:
        super().__init__(f"robot safety stop: {reason} (the robot was stopped; check it "
                         f"before resetting)")
        self.reason = reason
        self.info = info if info is not None else {}


def check_velocity(device: Device, velocity: Any) -> np.ndarray:
    """`velocity` as a float64 vector of the device's action size, or a ValueError."""
    v = np.asarray(velocity, dtype=np.float64)
    shape = np.shape(device.action_low)
    if v.shape != shape:
        raise ValueError(f"{device.name}: a command must have shape {shape}, got {v.shape}")
    return v
