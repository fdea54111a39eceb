"""The simulated UR5 behind ur_rtde's interfaces (`RTDEControlInterface`,
`RTDEReceiveInterface`, `DashboardClient`), with the names and semantics the driver
`mintime.robots.ur5` uses: its speedJ calls, its state reads, its protective-stop handling, its
disconnect.

`SimulatedUR5`: the UR5's standard DH kinematics (Universal Robots' published parameters, as
SenseAct's ``ur_setups`` list them), a wrist camera looking along the tool axis, and a 24-inch
monitor in front of the home posture on which a red disc (the target) is drawn at a random
place each episode, as ReLoD's ``MonitorTarget`` draws it (a 7-unit-radius disc on a 160 x 90
canvas, 20 units of margin). ``speedJ`` ramps the joint velocities to the command at the given
acceleration (leading axis), as the controller does; a tool that reaches the monitor, or a
joint past the UR5's +-2 pi range, makes a protective stop. ``moveJ`` blocks for its duration.

With ``clock="step"`` (the default, ``robot="sim"``) every velocity command advances the
simulated clock by one command cycle (`cycle` seconds, the task's ``dt / action_repeat``), and
blocking motions advance it by their duration: runs are deterministic and faster than real
time. With ``clock="wall"`` (hosted by `mintime.robots.sim_host` for the kill tests, the task
in another process) the arm moves on the wall clock: `tick(now)` integrates it up to
``time.monotonic()``, commands only set the target, and ``moveJ`` goes to its target at once
(the reset is not what is modelled there). Nothing here imports an SDK; with ``robot="sim"``
the driver runs its real code path against this model.

**The RTDE watchdog** (ur_rtde's ``setWatchdog(min_frequency)`` / ``kickWatchdog()``: "the
default action taken is to shutdown the control, if the watchdog is not kicked with the minimum
frequency"): once set, the control script halts when no kick came within ``1 /
min_frequency`` seconds of the last one (hosted, a kick counts from when the client sent it):
the joints stop at that deadline (`halted_at`, the deadline on the world's clock:
``time.monotonic()`` in wall mode, however late the tick that finds it runs) and
``isProgramRunning()`` is false; a re-uploaded script has no watchdog until it is set again.
Without a watchdog the control script keeps executing the last ``speedJ`` (the registers keep
their last values; ``speedJ``'s `time` argument is only how long the controller runs the
command before the call returns): a lost connection (`disconnected`, or the client process
killed) changes nothing and the arm keeps moving, as the real controller would.
`stopped_at` is the world-clock time at which the joints last came to rest (None while moving).

One concept, one module (a little over 500 lines): the UR5's model and the three ur_rtde
interfaces over it share its state and clock and are not used apart.

Test hooks: ``SimulatedRTDEControl.triggerProtectiveStop`` (the SDK's own); the world records
the SDK calls it got in `calls` (name, args). Tested through the driver
(tests/test_robot_arms.py; docs/robots/ur5.md gives the random-policy hits).
"""

from __future__ import annotations

import math
import time
import types
from dataclasses import dataclass
from typing import Any

import numpy as np

from mintime.robots.sim_host import request_time
from mintime.robots.sim_scene import CallRecorder, PinholeCamera, paint, rot_z

#: The UR5's standard DH parameters (Universal Robots; the `ik_params` of SenseAct's UR5 setups):
#: d1, a2, a3, d4, d5, d6 in metres, alpha = (pi/2, 0, 0, pi/2, -pi/2, 0).
UR5_D = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
UR5_A = (0.0, -0.42500, -0.39225, 0.0, 0.0, 0.0)
UR5_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
#: The UR5's joint range (every joint +-2 pi, the hardware's).
UR5_HARDWARE_LIMIT = 2 * math.pi
#: ur_rtde / UR safety modes (getSafetyMode) the drivers look at.
UR_SAFETY_NORMAL = 1
UR_SAFETY_PROTECTIVE_STOP = 3
#: UR robot mode "running" (getRobotMode).
UR_ROBOT_MODE_RUNNING = 7


def ur5_forward_kinematics(q: Any) -> np.ndarray:
    """The UR5's tool-flange pose (4 x 4, base frame) at joint angles `q` (6, rad)."""
    q = np.asarray(q, dtype=np.float64)
    pose = np.eye(4)
    for i in range(6):
        ct, st = math.cos(q[i]), math.sin(q[i])
        ca, sa = math.cos(UR5_ALPHA[i]), math.sin(UR5_ALPHA[i])
        pose = pose @ np.array([[ct, -st * ca, st * sa, UR5_A[i] * ct],
                                [st, ct * ca, -ct * sa, UR5_A[i] * st],
                                [0.0, sa, ca, UR5_D[i]],
                                [0.0, 0.0, 0.0, 1.0]])
    return pose


#: The camera in the flange frame: looking along the tool z axis, image x = -flange x, image
#: y = -flange y (upright at the home posture), 3 cm in front of the flange (our mount).
UR5_CAMERA_ROTATION = rot_z(math.pi)
UR5_CAMERA_OFFSET = np.array([0.0, 0.0, 0.03])


@dataclass
class MonitorGeometry:
    """The monitor the UR5 faces: a vertical screen in the plane y = `plane_y` facing +y (the
    arm), centred at (x, z) = `centre`, `size` = (width, height) metres (a 24-inch 16:9 screen:
    0.53 x 0.30 m). ReLoD's target: a disc of radius 7 on a 160 x 90 canvas filling the
    screen, its centre at least radius + 20 units from the edges (ReLoD's ``MonitorTarget``)."""

    plane_y: float
    centre: tuple[float, float]
    size: tuple[float, float] = (0.53, 0.30)
    canvas: tuple[float, float] = (160.0, 90.0)
    radius_units: float = 7.0
    margin_units: float = 20.0

    @property
    def radius(self) -> float:
        return self.radius_units / self.canvas[0] * self.size[0]

    def draw(self, rng: np.random.Generator) -> tuple[float, float]:
        """A new target centre (x, z) in metres, as ReLoD's MonitorTarget.reset_plot draws it."""
        w, h = self.canvas
        r, m = self.radius_units, self.margin_units
        cx = r + m + rng.random() * (w - 2 * r - 2 * m)
        cy = r + m + rng.random() * (h - 2 * r - 2 * m)
        x = self.centre[0] + (cx / w - 0.5) * self.size[0]
        z = self.centre[1] + (cy / h - 0.5) * self.size[1]
        return float(x), float(z)


#: The UR5 scene's colours: wall, floor, ceiling, bezel, screen (two grid shades), the target.
UR5_PALETTE = np.array([(118, 112, 104), (84, 74, 64), (196, 196, 200), (20, 20, 22),
                        (34, 38, 50), (44, 48, 62), (228, 24, 28)], dtype=np.uint8)


class SimulatedUR5(CallRecorder):
    """A UR5 with a wrist camera facing a monitor: the world behind the ur_rtde fakes.

    `cycle`: simulated seconds per speedJ call. `home`: where the arm starts (and the monitor
    is placed from: the camera at `home` looks at the screen centre from `monitor_distance`).
    `rtde_control()`, `rtde_receive()` and `dashboard()` give the SDK-facing objects.
    """

    def __init__(self, home: Any, cycle: float = 0.04, image_size: tuple[int, int] = (90, 160),
                 hfov: float = math.radians(70.0), monitor_distance: float = 0.47,
                 clock: str = "step") -> None:
        super().__init__()
        if clock not in ("step", "wall"):
            raise ValueError(f"clock must be 'step' or 'wall', got {clock!r}")
        self.clock = clock
        self.cycle = float(cycle)
        #: The RTDE watchdog's timeout (s; None: not set) and its last kick (world clock).
        self.watchdog_timeout: float | None = None
        self.last_kick = 0.0
        self.halted_at: float | None = None
        self.stopped_at: float | None = None
        self._wall: float | None = None
        self._segment_end: float | None = None
        self.home = np.asarray(home, dtype=np.float64).copy()
        self.q = self.home.copy()
        self.qd = np.zeros(6)
        self.target_qd = np.zeros(6)
        self.acceleration = 1.4
        self.time = 0.0
        self.connected = False
        self.program_running = False
        self.protective_stop = False
        self.camera = PinholeCamera(image_size, hfov)
        position, rotation = self.camera_pose(self.home)
        forward = rotation[:, 2]
        # The screen faces the camera's home view: its plane is y = const in front of it.
        t = monitor_distance / abs(forward[1])
        centre = position + t * forward
        self.monitor = MonitorGeometry(plane_y=float(centre[1]),
                                       centre=(float(centre[0]), float(centre[2])))
        self.target = self.monitor.centre
        self._image_cache: tuple[Any, np.ndarray] | None = None

    # -- the model ---------------------------------------------------------------------------
    def camera_pose(self, q: Any) -> tuple[np.ndarray, np.ndarray]:
        flange = ur5_forward_kinematics(q)
        rotation = flange[:3, :3] @ UR5_CAMERA_ROTATION
        position = flange[:3, 3] + flange[:3, :3] @ UR5_CAMERA_OFFSET
        return position, rotation

    def now(self) -> float:
        """The world's clock: simulated seconds (step); wall: ``time.monotonic()``, or inside
        `tick` the end of the stretch being integrated."""
        if self.clock == "wall":
            return self._segment_end if self._segment_end is not None else time.monotonic()
        return self.time

    def command_time(self) -> float:
        """When the command being served was issued: `now`, or hosted (wall clock) the
        client's send time (`mintime.robots.sim_host.request_time`)."""
        return request_time() if self.clock == "wall" else self.time

    def tick(self, now: float) -> None:
        """Wall clock: integrate up to `now` (``time.monotonic()``), halting the control script
        at the watchdog's deadline when it falls in between (a late tick integrates the
        stretch piecewise: the halt is at the deadline, however late the tick)."""
        if self._wall is None:
            self._wall = now
            return
        start = self._wall
        if now <= start:
            return
        try:
            deadline = self._watchdog_deadline()
            if deadline is not None and deadline <= now:
                deadline = max(deadline, start)
                self._segment_end = deadline
                self.advance(deadline - start)
                self._halt(deadline)
                start = deadline
            self._segment_end = now
            self.advance(now - start)
        finally:
            self._segment_end = None
        self._wall = now

    def _watchdog_deadline(self) -> float | None:
        if self.watchdog_timeout is None or not self.program_running:
            return None
        return self.last_kick + self.watchdog_timeout

    def _halt(self, at: float) -> None:
        """The watchdog fired at `at`: the control script stops, and so do the joints."""
        self.record("watchdog halt", at)
        self.program_running = False
        self.watchdog_timeout = None
        self.halted_at = at
        self._rest()

    def _rest(self) -> None:
        moving = bool(np.any(self.qd != 0.0))
        self.qd[:] = 0.0
        self.target_qd[:] = 0.0
        if moving or self.stopped_at is None:
            self.stopped_at = self.now()

    def advance(self, duration: float) -> None:
        """Integrate `duration` simulated seconds: velocities ramp to the command at
        `acceleration` (the leading axis's, the others scaled with it), positions follow. On
        the step clock a watchdog deadline passed on the way halts the script at its end."""
        if self.clock == "step":
            deadline = self._watchdog_deadline()
            if deadline is not None and deadline < self.time + duration - 1e-12:
                self._halt(deadline)
        if self.protective_stop or not self.program_running:
            if np.any(self.qd != 0.0):
                self._rest()
            self.time += duration
            return
        delta = self.target_qd - self.qd
        largest = float(np.max(np.abs(delta)))
        ramp = self.acceleration * duration
        new = self.target_qd.copy() if largest <= ramp else self.qd + delta * (ramp / largest)
        self.q = self.q + 0.5 * (self.qd + new) * duration
        was_moving = bool(np.any(self.qd != 0.0))
        self.qd = new
        self.time += duration
        if np.any(new != 0.0):
            self.stopped_at = None
        elif was_moving:
            self.stopped_at = self.now()
        self._check_collisions()

    def _check_collisions(self) -> None:
        position, _ = self.camera_pose(self.q)
        flange = ur5_forward_kinematics(self.q)[:3, 3]
        beyond = min(position[1], flange[1]) <= self.monitor.plane_y + 0.01
        if beyond or np.any(np.abs(self.q) > UR5_HARDWARE_LIMIT):
            self.protective_stop = True
            self._rest()

    def draw_target(self, rng: np.random.Generator) -> None:
        self.target = self.monitor.draw(rng)

    def draw_target_seeded(self, seed: int) -> None:
        """`draw_target` from a generator seeded with `seed` (a hosted world's target)."""
        self.draw_target(np.random.default_rng(int(seed)))

    def target_state(self) -> tuple[float, float]:
        return self.target

    def set_target_state(self, state: Any) -> None:
        self.target = (float(state[0]), float(state[1]))

    def disconnected(self, connection: int) -> None:
        """A client's connection closed: the controller carries on (see the module docstring:
        only the watchdog stops it)."""
        self.record("connection lost", connection)

    def render(self) -> np.ndarray:
        """The wrist camera's RGB image (H, W, 3): wall, monitor bezel, dark screen with a faint
        grid, the red target disc; floor and ceiling where a ray misses the wall plane."""
        key = (tuple(self.q), self.target)
        if self._image_cache is not None and self._image_cache[0] == key:
            return self._image_cache[1]
        position, rotation = self.camera_pose(self.q)
        rays = self.camera.world_rays(rotation)
        m = self.monitor
        hit, x, z = self.camera.on_plane(position, rays, 1, m.plane_y, 0, 2)
        u, v = x - m.centre[0], z - m.centre[1]
        hw, hh = m.size[0] / 2, m.size[1] / 2
        screen = hit & (np.abs(u) <= hw) & (np.abs(v) <= hh)
        bezel = hit & (np.abs(u) <= hw + 0.015) & (np.abs(v) <= hh + 0.015)
        grid = (np.floor(u / 0.04) + np.floor(v / 0.04)) % 2 == 0
        tx, tz = self.target[0] - m.centre[0], self.target[1] - m.centre[1]
        disc = screen & ((u - tx) ** 2 + (v - tz) ** 2 <= m.radius ** 2)
        labels = np.where(hit, 0, np.where(rays[:, 2] < 0, 1, 2))
        labels = np.where(bezel, 3, labels)
        labels = np.where(screen, np.where(grid, 4, 5), labels)
        labels = np.where(disc, 6, labels)
        out = paint(labels, UR5_PALETTE, self.camera.size)
        self._image_cache = (key, out)
        return out

    # -- the SDK-facing objects ----------------------------------------------------------------
    def rtde_control(self, hostname: str = "sim") -> SimulatedRTDEControl:
        return SimulatedRTDEControl(self, hostname)

    def rtde_receive(self, hostname: str = "sim") -> SimulatedRTDEReceive:
        return SimulatedRTDEReceive(self, hostname)

    def dashboard(self, hostname: str = "sim") -> SimulatedDashboardClient:
        return SimulatedDashboardClient(self, hostname)

    def sdk(self) -> types.SimpleNamespace:
        """The three ur_rtde modules' constructors, as the driver's factory uses them."""
        world = self
        return types.SimpleNamespace(
            RTDEControlInterface=lambda hostname, *a, **k: world.rtde_control(hostname),
            RTDEReceiveInterface=lambda hostname, *a, **k: world.rtde_receive(hostname),
            DashboardClient=lambda hostname, *a, **k: world.dashboard(hostname),
        )


def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """The axis-angle vector (rx, ry, rz) of a rotation matrix (UR's pose convention)."""
    cos = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0],
                     rotation[1, 0] - rotation[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-9:  # angle near pi: the axis from the diagonal
        axis = np.sqrt(np.maximum((np.diag(rotation) + 1.0) / 2.0, 0.0))
        norm = np.linalg.norm(axis)
    return axis / norm * angle


#: The controller's base frame is the DH base frame turned by pi about z (UR's convention).
UR5_BASE = rot_z(math.pi)


def _tcp_pose(world: SimulatedUR5, q: Any) -> list[float]:
    """The TCP (the flange: no tool offset) pose [x, y, z, rx, ry, rz] in the base frame."""
    flange = ur5_forward_kinematics(q)
    position = UR5_BASE @ flange[:3, 3]
    rotation = UR5_BASE @ flange[:3, :3]
    return [*position.tolist(), *rotation_vector(rotation).tolist()]


class SimulatedRTDEControl:
    """`rtde_control.RTDEControlInterface` over a `SimulatedUR5` (the methods the driver uses,
    with ur_rtde's signatures and boolean results)."""

    def __init__(self, world: SimulatedUR5, hostname: str) -> None:
        self.world = world
        self.hostname = hostname
        world.connected = True
        world.program_running = True
        world.record("RTDEControlInterface", hostname)

    def _ready(self) -> bool:
        w = self.world
        return w.connected and w.program_running and not w.protective_stop

    def speedJ(self, qd: Any, acceleration: float = 0.5, time: float = 0.0) -> bool:
        """Accelerate the joints to `qd` (rad/s) at `acceleration` (rad/s^2, leading axis);
        the simulated clock advances one command cycle."""
        w = self.world
        w.record("speedJ", list(qd), acceleration, time)
        if not self._ready():
            return False
        w.target_qd = np.asarray(qd, dtype=np.float64).copy()
        w.acceleration = float(acceleration)
        if w.clock == "step":
            w.advance(w.cycle)
        return True

    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        """Enable the RTDE watchdog: the script halts when no kick comes within
        ``1 / min_frequency`` s (the module docstring); this call counts as a kick."""
        w = self.world
        w.record("setWatchdog", min_frequency)
        if not (w.connected and w.program_running) or not min_frequency > 0:
            return False
        w.watchdog_timeout = 1.0 / float(min_frequency)
        w.last_kick = w.command_time()
        return True

    def kickWatchdog(self) -> bool:
        w = self.world
        w.record("kickWatchdog")
        w.last_kick = w.command_time()
        return w.connected and w.program_running

    def speedStop(self, a: float = 10.0) -> bool:
        """Decelerate to a stop at `a` rad/s^2 (the clock advances by the braking time)."""
        w = self.world
        w.record("speedStop", a)
        w.target_qd = np.zeros(6)
        if not (w.connected and w.program_running):
            return False
        w.acceleration = float(a)
        if w.clock == "step":
            braking = float(np.max(np.abs(w.qd))) / max(float(a), 1e-9)
            w.advance(braking)
            w._rest()
        return True

    def moveJ(self, q: Any, speed: float = 1.05, acceleration: float = 1.4,
              asynchronous: bool = False) -> bool:
        """Move to joint positions `q` (blocking): the clock advances by the move's duration."""
        w = self.world
        w.record("moveJ", list(q), speed, acceleration, asynchronous)
        if not self._ready():
            return False
        q = np.asarray(q, dtype=np.float64)
        distance = float(np.max(np.abs(q - w.q)))
        if w.clock == "step":
            w.time += distance / speed + speed / acceleration
        w.q = q.copy()
        w._rest()
        return True

    def stopScript(self) -> None:
        w = self.world
        w.record("stopScript")
        w.program_running = False
        w.watchdog_timeout = None
        w._rest()

    def reuploadScript(self) -> bool:
        w = self.world
        w.record("reuploadScript")
        w.program_running = w.connected
        w.watchdog_timeout = None  # a new script: no watchdog until it is set again
        return w.program_running

    def disconnect(self) -> None:
        w = self.world
        w.record("disconnect")
        w.connected = False
        w.program_running = False
        w.watchdog_timeout = None
        w._rest()

    def reconnect(self) -> bool:
        self.world.record("reconnect")
        self.world.connected = True
        return True

    def isConnected(self) -> bool:
        return self.world.connected

    def isProgramRunning(self) -> bool:
        return self.world.program_running

    def triggerProtectiveStop(self) -> bool:
        """ur_rtde's own call (used by the tests): the arm stops in a protective stop."""
        w = self.world
        w.record("triggerProtectiveStop")
        w.protective_stop = True
        w._rest()
        return True

    def getForwardKinematics(self, q: Any = (), tcp_offset: Any = ()) -> list[float]:
        """The TCP pose [x, y, z, rx, ry, rz] at joint angles `q` (the current ones if empty)."""
        q = self.world.q if len(q) == 0 else np.asarray(q, dtype=np.float64)
        return _tcp_pose(self.world, q)


class SimulatedRTDEReceive:
    """`rtde_receive.RTDEReceiveInterface` over a `SimulatedUR5`."""

    def __init__(self, world: SimulatedUR5, hostname: str) -> None:
        self.world = world
        self.hostname = hostname
        world.record("RTDEReceiveInterface", hostname)

    def getActualQ(self) -> list[float]:
        return self.world.q.tolist()

    def getActualQd(self) -> list[float]:
        return self.world.qd.tolist()

    def getActualTCPPose(self) -> list[float]:
        return _tcp_pose(self.world, self.world.q)

    def getSafetyMode(self) -> int:
        return UR_SAFETY_PROTECTIVE_STOP if self.world.protective_stop else UR_SAFETY_NORMAL

    def getRobotMode(self) -> int:
        return UR_ROBOT_MODE_RUNNING

    def isProtectiveStopped(self) -> bool:
        return self.world.protective_stop

    def isEmergencyStopped(self) -> bool:
        return False

    def getTimestamp(self) -> float:
        return self.world.time

    def isConnected(self) -> bool:
        return self.world.connected

    def disconnect(self) -> None:
        self.world.record("receive.disconnect")


class SimulatedDashboardClient:
    """`dashboard_client.DashboardClient`: unlocks a protective stop."""

    def __init__(self, world: SimulatedUR5, hostname: str) -> None:
        self.world = world
        self.hostname = hostname
        self._connected = False

    def connect(self, timeout_ms: int = 2000) -> None:
        self._connected = True

    def isConnected(self) -> bool:
        return self._connected

    def closeSafetyPopup(self) -> None:
        self.world.record("closeSafetyPopup")

    def unlockProtectiveStop(self) -> None:
        self.world.record("unlockProtectiveStop")
        self.world.protective_stop = False

    def disconnect(self) -> None:
        self._connected = False
