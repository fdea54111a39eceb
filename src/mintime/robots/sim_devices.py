"""Simulated robots behind the SDKs' own interfaces: the UR5 (ur_rtde), the Franka Emika Panda
(panda-python) and the Anki Vector (wirepod-vector-sdk).

Each fake has the SDK's class and method names and their semantics as far as the drivers in
`mintime.robots.ur5`, `mintime.robots.franka` and `mintime.robots.vector` use them, so with
``robot="sim"`` a driver runs its real code path (its speedJ / set_control / set_wheel_motors
calls, its state reads, its protective-stop and cliff handling, its disconnect) against a
kinematic model. Nothing here imports an SDK.

Every fake integrates a cheap kinematic model in *simulated* time: each velocity command
(``speedJ``, ``IntegratedVelocity.set_control``, ``motors.set_wheel_motors``) advances the
simulated clock by one command cycle (`cycle` seconds, the task's ``dt / action_repeat``), and
blocking motions (``moveJ``, ``move_to_joint_position``, ``drive_straight``, ``turn_in_place``)
advance it by their duration. Runs are deterministic and faster than real time. Each world
also renders its camera: a pinhole camera (square pixels) cast against one or a few planes
(`PinholeCamera`), NumPy only, a few hundred microseconds for a 90 x 160 image.

The worlds (the numbers in them are the kinematic facts of the robots and the geometry of the
paper's set-ups, Sec. 6; choices of ours are marked as such):

- `SimulatedUR5`: the UR5's standard DH kinematics (Universal Robots' published parameters, as
  SenseAct's ``ur_setups`` list them), a wrist camera looking along the tool axis, and a 24-inch
  monitor in front of the home posture on which a red disc (the target) is drawn at a random
  place each episode, as ReLoD's ``MonitorTarget`` draws it (a 7-unit-radius disc on a 160 x 90
  canvas, 20 units of margin). ``speedJ`` ramps the joint velocities to the command at the given
  acceleration (leading axis), as the controller does; a tool that reaches the monitor, or a
  joint past the UR5's +-2 pi range, makes a protective stop.
- `SimulatedPanda`: the Panda's kinematics (Franka's published modified-DH parameters, flange
  and hand offsets), a camera on the hand looking along its z axis, and a table (z = 0) with a
  red bean bag (an ellipse on the table) placed at random each episode. The joint-velocity
  controller (``IntegratedVelocity``) tracks its command exactly; a joint past the Panda's
  hardware limits makes a reflex (``robot_mode`` kReflex, ``current_errors`` set).
- `SimulatedVector`: a differential drive (track 48 mm) in a walled 0.4 m square arena with
  the charger symbol (a 10 cm blue square on a white border, our choice) on one wall; the
  camera (90 degrees wide, 3 cm above the floor) looks straight ahead. The arena's size and the
  symbol's were chosen so that a random policy hits the goal about as often as Table 2 says the
  real one did (docs/robots/vector.md).

Tested through the drivers (tests/test_robot_arms.py, tests/test_vector.py): command signs and
speeds, stops, protective stop / reflex / cliff / pick-up, the workspace boxes, the goal images,
random-policy hits (docs/robots/*.md give the counts per 20K steps).

Test hooks (not SDK methods): ``SimulatedRTDEControl.triggerProtectiveStop`` is the SDK's own;
``SimulatedPanda.inject_reflex()``; ``SimulatedVector.inject(cliff=..., picked_up=...,
on_charger=...)``. Each world records the SDK calls it got in `calls` (name, args).
"""

from __future__ import annotations

import math
import types
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# -- a pinhole camera cast against planes --------------------------------------------------------


class PinholeCamera:
    """Rays of a pinhole camera of `size` (H, W) and horizontal field of view `hfov` (rad),
    square pixels, in the camera frame (x right, y down, z forward), one per pixel centre."""

    def __init__(self, size: tuple[int, int], hfov: float) -> None:
        self.size = (int(size[0]), int(size[1]))
        h, w = self.size
        f = (w / 2.0) / math.tan(hfov / 2.0)
        x = (np.arange(w) + 0.5 - w / 2.0) / f
        y = (np.arange(h) + 0.5 - h / 2.0) / f
        xx, yy = np.meshgrid(x, y)
        self.rays = np.stack([xx.ravel(), yy.ravel(), np.ones(h * w)], axis=1).astype(np.float32)

    def world_rays(self, rotation: np.ndarray) -> np.ndarray:
        """Ray directions in the world, (H W, 3): `rotation`'s columns are the camera axes."""
        return self.rays @ rotation.T.astype(np.float32)

    def on_plane(self, position: np.ndarray, rays: np.ndarray, normal_axis: int, level: float,
                 axis_u: int, axis_v: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where each ray meets the plane ``world[normal_axis] = level``: a mask of the rays
        that meet it in front of the camera, and the world coordinates `axis_u`, `axis_v` of
        the meeting points (the camera's own where the mask is false)."""
        denom = rays[:, normal_axis]
        height = level - float(position[normal_axis])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = height / denom
        hit = np.isfinite(t) & (t > 0)
        t = np.where(hit, t, 0.0)
        u = position[axis_u] + t * rays[:, axis_u]
        v = position[axis_v] + t * rays[:, axis_v]
        return hit, u, v


def _paint(labels: np.ndarray, palette: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The RGB image (H, W, 3) of per-pixel labels (indices into `palette`, (n, 3) uint8)."""
    return palette[labels].reshape(size[0], size[1], 3)


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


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


class _Recorder:
    """The SDK calls a world got, for tests: `calls` is a list of (name, args)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...]]] = []

    def record(self, name: str, *args: Any) -> None:
        self.calls.append((name, args))
        if len(self.calls) > 10_000:
            del self.calls[:5_000]

    def called(self, name: str) -> int:
        return sum(1 for n, _ in self.calls if n == name)


# -- the UR5 -------------------------------------------------------------------------------------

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
UR5_CAMERA_ROTATION = _rot_z(math.pi)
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


class SimulatedUR5(_Recorder):
    """A UR5 with a wrist camera facing a monitor: the world behind the ur_rtde fakes.

    `cycle`: simulated seconds per speedJ call. `home`: where the arm starts (and the monitor
    is placed from: the camera at `home` looks at the screen centre from `monitor_distance`).
    `rtde_control()`, `rtde_receive()` and `dashboard()` give the SDK-facing objects.
    """

    def __init__(self, home: Any, cycle: float = 0.04, image_size: tuple[int, int] = (90, 160),
                 hfov: float = math.radians(70.0), monitor_distance: float = 0.47) -> None:
        super().__init__()
        self.cycle = float(cycle)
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

    def advance(self, duration: float) -> None:
        """Integrate `duration` simulated seconds: velocities ramp to the command at
        `acceleration` (the leading axis's, the others scaled with it), positions follow."""
        if self.protective_stop or not self.program_running:
            self.qd[:] = 0.0
            self.time += duration
            return
        delta = self.target_qd - self.qd
        largest = float(np.max(np.abs(delta)))
        ramp = self.acceleration * duration
        new = self.target_qd.copy() if largest <= ramp else self.qd + delta * (ramp / largest)
        self.q = self.q + 0.5 * (self.qd + new) * duration
        self.qd = new
        self.time += duration
        self._check_collisions()

    def _check_collisions(self) -> None:
        position, _ = self.camera_pose(self.q)
        flange = ur5_forward_kinematics(self.q)[:3, 3]
        beyond = min(position[1], flange[1]) <= self.monitor.plane_y + 0.01
        if beyond or np.any(np.abs(self.q) > UR5_HARDWARE_LIMIT):
            self.protective_stop = True
            self.qd[:] = 0.0
            self.target_qd[:] = 0.0

    def draw_target(self, rng: np.random.Generator) -> None:
        self.target = self.monitor.draw(rng)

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
        out = _paint(labels, UR5_PALETTE, self.camera.size)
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


#: The controller's base frame is the DH base frame turned by pi about z (UR's convention).
UR5_BASE = _rot_z(math.pi)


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
        w.advance(w.cycle)
        return True

    def speedStop(self, a: float = 10.0) -> bool:
        """Decelerate to a stop at `a` rad/s^2 (the clock advances by the braking time)."""
        w = self.world
        w.record("speedStop", a)
        w.target_qd = np.zeros(6)
        if not (w.connected and w.program_running):
            return False
        w.acceleration = float(a)
        braking = float(np.max(np.abs(w.qd))) / max(float(a), 1e-9)
        w.advance(braking)
        w.qd[:] = 0.0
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
        w.time += distance / speed + speed / acceleration
        w.q = q.copy()
        w.qd[:] = 0.0
        w.target_qd[:] = 0.0
        return True

    def stopScript(self) -> None:
        w = self.world
        w.record("stopScript")
        w.program_running = False
        w.qd[:] = 0.0
        w.target_qd[:] = 0.0

    def reuploadScript(self) -> bool:
        w = self.world
        w.record("reuploadScript")
        w.program_running = w.connected
        return w.program_running

    def disconnect(self) -> None:
        w = self.world
        w.record("disconnect")
        w.connected = False
        w.program_running = False
        w.qd[:] = 0.0
        w.target_qd[:] = 0.0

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
        w.qd[:] = 0.0
        w.target_qd[:] = 0.0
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


# -- the Franka Emika Panda ----------------------------------------------------------------------

#: Franka's modified DH parameters of the Panda (joints 1-7 and the flange), metres and rad.
PANDA_A = (0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088, 0.0)
PANDA_D = (0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0, 0.107)
PANDA_ALPHA = (0.0, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2,
               math.pi / 2, 0.0)
#: The Franka Hand's TCP: 0.1034 m past the flange, turned -pi/4 about z (libfranka's default
#: F_T_EE, as panda_py.fk uses it).
PANDA_HAND_OFFSET = 0.1034
#: The Panda's hardware joint limits (Franka's datasheet; panda_py.constants.JOINT_LIMITS_*).
PANDA_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
PANDA_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
#: panda_py.constants.JOINT_POSITION_START.
PANDA_START = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])


def _mdh(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array([[ct, -st, 0.0, a],
                     [st * ca, ct * ca, -sa, -d * sa],
                     [st * sa, ct * sa, ca, d * ca],
                     [0.0, 0.0, 0.0, 1.0]])


def panda_fk(q: Any) -> np.ndarray:
    """The Panda's end-effector (Franka Hand TCP) pose, 4 x 4 in the base frame, at `q` (7)
    (panda_py.fk's result; the start pose gives (0.307, 0, 0.487))."""
    q = np.asarray(q, dtype=np.float64)
    pose = np.eye(4)
    for i in range(8):
        pose = pose @ _mdh(PANDA_A[i], PANDA_D[i], PANDA_ALPHA[i], q[i] if i < 7 else 0.0)
    hand = np.eye(4)
    hand[:3, :3] = _rot_z(-math.pi / 4)
    hand[2, 3] = PANDA_HAND_OFFSET
    return pose @ hand


class RobotMode:
    """libfranka.RobotMode values the driver reads."""

    kOther = 0
    kIdle = 1
    kMove = 2
    kGuiding = 3
    kReflex = 4
    kUserStopped = 5
    kAutomaticErrorRecovery = 6


@dataclass
class SimulatedErrors:
    """libfranka.Errors: true when any error is set."""

    active: list[str] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.active)

    def __repr__(self) -> str:
        return f"Errors({', '.join(self.active) or 'none'})"


@dataclass
class SimulatedRobotState:
    """The fields of libfranka.RobotState the driver reads (O_T_EE column-major, as
    libfranka's)."""

    q: list[float]
    dq: list[float]
    O_T_EE: list[float]
    robot_mode: int
    current_errors: SimulatedErrors
    time_s: float


@dataclass
class BeanBag:
    """The bean bag on the table: an ellipse (semi-axes metres) centred at `centre` (x, y),
    turned by `angle`. `draw` places it uniformly in `area` ((x low, x high), (y low, y high)):
    x 0.45..0.62 m (the TCP's x over the reset postures' draws), y -0.08..0.08 m, so that it
    lies under the wrist camera's reach as a person places it (ReLoD's dense reacher drew its
    target in x 0.5..0.7, y -0.1..0.1). Its size, 10.4 x 7.2 cm, was chosen so that a random
    policy's hits match Table 2 (docs/robots/franka.md)."""

    centre: tuple[float, float] = (0.55, 0.0)
    axes: tuple[float, float] = (0.052, 0.036)
    angle: float = 0.0
    area: tuple[tuple[float, float], tuple[float, float]] = ((0.45, 0.62), (-0.08, 0.08))

    def draw(self, rng: np.random.Generator) -> None:
        (x0, x1), (y0, y1) = self.area
        self.centre = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)))
        self.angle = float(rng.uniform(0.0, math.pi))


#: The Franka scene's colours: wall, floor, table (two grid shades), the bean bag.
PANDA_PALETTE = np.array([(170, 176, 184), (70, 70, 72), (166, 134, 98), (156, 124, 90),
                          (200, 28, 44)], dtype=np.uint8)


class SimulatedPanda(_Recorder):
    """A Panda with a hand camera above a table with a bean bag: the world behind the
    panda-python fakes. `cycle`: simulated seconds per `set_control` call."""

    def __init__(self, start: Any, cycle: float = 0.04, image_size: tuple[int, int] = (90, 160),
                 hfov: float = math.radians(70.0), bag: BeanBag | None = None) -> None:
        super().__init__()
        self.cycle = float(cycle)
        self.q = np.asarray(start, dtype=np.float64).copy()
        self.dq = np.zeros(7)
        self.time = 0.0
        self.mode = RobotMode.kIdle
        self.errors = SimulatedErrors()
        self.connected = False
        self.controller: SimulatedIntegratedVelocity | None = None
        self.camera = PinholeCamera(image_size, hfov)
        self.bag = bag if bag is not None else BeanBag()
        self._image_cache: tuple[Any, np.ndarray] | None = None

    def advance(self, velocity: np.ndarray, duration: float) -> None:
        if self.mode == RobotMode.kReflex or self.errors:
            self.dq[:] = 0.0
            self.time += duration
            return
        q = self.q + velocity * duration
        if np.any(q < PANDA_LOWER) or np.any(q > PANDA_UPPER):
            self.inject_reflex("joint_position_limits_violation")
            self.time += duration
            return
        self.q = q
        self.dq = velocity.copy()
        self.time += duration

    def inject_reflex(self, error: str = "cartesian_reflex") -> None:
        """A reflex (a collision, a limit): the controller stops, the mode is kReflex."""
        self.record("reflex", error)
        self.mode = RobotMode.kReflex
        self.errors = SimulatedErrors([error])
        self.dq[:] = 0.0
        if self.controller is not None:
            self.controller.running = False
        self.controller = None

    def camera_pose(self, q: Any) -> tuple[np.ndarray, np.ndarray]:
        pose = panda_fk(q)
        # The camera looks along the hand's z axis from 2 cm in front of the TCP's base plate
        # (our mount; image x = hand x, image y = hand y).
        return pose[:3, 3] - 0.02 * pose[:3, 2], pose[:3, :3]

    def render(self) -> np.ndarray:
        """The hand camera's RGB image: the table (wood, a faint grid) with the red bean bag,
        the floor past the table's edge (x 0.2..1.0, y -0.6..0.6 m), a wall where a ray does
        not meet the floor plane."""
        key = (tuple(self.q), self.bag.centre, self.bag.angle)
        if self._image_cache is not None and self._image_cache[0] == key:
            return self._image_cache[1]
        position, rotation = self.camera_pose(self.q)
        rays = self.camera.world_rays(rotation)
        hit, u, v = self.camera.on_plane(position, rays, 2, 0.0, 0, 1)
        table = hit & (u >= 0.2) & (u <= 1.0) & (np.abs(v) <= 0.6)
        grid = (np.floor(u / 0.05) + np.floor(v / 0.05)) % 2 == 0
        cx, cy = self.bag.centre
        c, s = math.cos(self.bag.angle), math.sin(self.bag.angle)
        du, dv = u - cx, v - cy
        a, b = self.bag.axes
        inside = ((c * du + s * dv) / a) ** 2 + ((-s * du + c * dv) / b) ** 2 <= 1.0
        labels = np.where(hit, 1, 0)
        labels = np.where(table, np.where(grid, 2, 3), labels)
        labels = np.where(table & inside, 4, labels)
        out = _paint(labels, PANDA_PALETTE, self.camera.size)
        self._image_cache = (key, out)
        return out

    def state(self) -> SimulatedRobotState:
        pose = panda_fk(self.q)
        return SimulatedRobotState(q=self.q.tolist(), dq=self.dq.tolist(),
                                   O_T_EE=pose.T.ravel().tolist(), robot_mode=self.mode,
                                   current_errors=SimulatedErrors(list(self.errors.active)),
                                   time_s=self.time)

    def sdk(self) -> types.SimpleNamespace:
        """A stand-in for the `panda_py` module: Panda, controllers, fk, libfranka."""
        world = self
        return types.SimpleNamespace(
            Panda=lambda hostname, *a, **k: SimulatedPandaArm(world, hostname),
            controllers=types.SimpleNamespace(
                IntegratedVelocity=lambda *a, **k: SimulatedIntegratedVelocity(world)),
            fk=panda_fk,
            libfranka=types.SimpleNamespace(RobotMode=RobotMode),
        )


class SimulatedIntegratedVelocity:
    """`panda_py.controllers.IntegratedVelocity`: joint velocities, integrated into a position
    target the robot tracks (here exactly). Each `set_control` advances the clock a cycle."""

    def __init__(self, world: SimulatedPanda) -> None:
        self.world = world
        self.velocity = np.zeros(7)
        self.running = False
        self.started = 0.0

    def set_control(self, velocity: Any) -> None:
        w = self.world
        self.velocity = np.asarray(velocity, dtype=np.float64).reshape(7).copy()
        w.record("set_control", self.velocity.tolist())
        if self.running and w.controller is self:
            w.advance(self.velocity, w.cycle)
        else:
            w.time += w.cycle

    def get_qd(self) -> np.ndarray:
        return self.velocity.copy()

    def get_time(self) -> float:
        return self.world.time - self.started


class SimulatedPandaArm:
    """`panda_py.Panda` over a `SimulatedPanda`."""

    def __init__(self, world: SimulatedPanda, hostname: str) -> None:
        self.world = world
        self.hostname = hostname
        world.connected = True
        world.record("Panda", hostname)

    def get_state(self) -> SimulatedRobotState:
        return self.world.state()

    def get_position(self) -> np.ndarray:
        return panda_fk(self.world.q)[:3, 3]

    def get_pose(self) -> np.ndarray:
        return panda_fk(self.world.q)

    @property
    def q(self) -> np.ndarray:
        return self.world.q.copy()

    def start_controller(self, controller: SimulatedIntegratedVelocity) -> None:
        w = self.world
        w.record("start_controller")
        if w.mode == RobotMode.kReflex or w.errors:
            raise RuntimeError("libfranka: cannot start a controller while in reflex mode")
        if w.controller is not None:
            w.controller.running = False
        controller.running = True
        controller.started = w.time
        w.controller = controller
        w.mode = RobotMode.kMove

    def stop_controller(self) -> None:
        w = self.world
        w.record("stop_controller")
        if w.controller is not None:
            w.controller.running = False
        w.controller = None
        w.dq[:] = 0.0
        if w.mode == RobotMode.kMove:
            w.mode = RobotMode.kIdle

    def is_moving(self) -> bool:
        return self.world.controller is not None

    def move_to_joint_position(self, positions: Any, speed_factor: float = 0.2,
                               **_: Any) -> bool:
        """Blocking move (stops a running controller first, as panda-py does); the clock
        advances by the move's duration at `speed_factor` of 2.62 rad/s."""
        w = self.world
        w.record("move_to_joint_position", list(np.asarray(positions, dtype=float)),
                 speed_factor)
        if w.mode == RobotMode.kReflex or w.errors:
            raise RuntimeError("libfranka: motion aborted by reflex")
        self.stop_controller()
        q = np.clip(np.asarray(positions, dtype=np.float64), PANDA_LOWER, PANDA_UPPER)
        w.time += float(np.max(np.abs(q - w.q))) / (2.62 * speed_factor) + 0.2
        w.q = q
        w.dq[:] = 0.0
        w.mode = RobotMode.kIdle
        return True

    def move_to_start(self, speed_factor: float = 0.2, **kwargs: Any) -> bool:
        return self.move_to_joint_position(PANDA_START, speed_factor, **kwargs)

    def recover(self) -> None:
        w = self.world
        w.record("recover")
        w.mode = RobotMode.kIdle
        w.errors = SimulatedErrors()

    def raise_error(self) -> None:
        if self.world.errors:
            raise RuntimeError(f"libfranka: {self.world.errors!r}")

    def get_robot(self) -> SimulatedPandaArm:
        return self


# -- the Anki Vector -----------------------------------------------------------------------------

#: Vector's wheel track (distance between the treads), metres (our measurement of the robot).
VECTOR_TRACK = 0.048
#: The camera's height above the floor and its horizontal field of view (our pinhole model of
#: Vector's wide-angle camera; the SDK's images are 640 x 360).
VECTOR_CAMERA_HEIGHT = 0.03
VECTOR_HFOV = math.radians(90.0)


@dataclass
class ChargerScene:
    """The arena: a square of half-side `half` metres with walls, the charger symbol (a blue
    square of side `side` m with a white border, our choice of pattern) on the wall x = +half,
    centred at y = 0, its centre `height` m above the floor. Vector starts facing it from
    `start` metres away."""

    half: float = 0.2
    side: float = 0.1
    height: float = 0.07
    start: float = 0.2


#: The Vector scene's colours: floor, wall, skirting, the symbol's white border, the symbol.
VECTOR_PALETTE = np.array([(92, 84, 76), (182, 180, 172), (120, 118, 112), (236, 236, 236),
                           (28, 64, 222)], dtype=np.uint8)


class SimulatedVector(_Recorder):
    """A Vector in the charger arena: the world behind the `anki_vector.Robot` fake.

    State: position (x, y) m, heading (rad, 0 = facing the charger wall), wheel speeds (mm/s).
    `cycle`: simulated seconds per `set_wheel_motors` call. Flags set by `inject`.
    """

    def __init__(self, cycle: float = 0.1, image_size: tuple[int, int] = (90, 160),
                 scene: ChargerScene | None = None) -> None:
        super().__init__()
        self.cycle = float(cycle)
        self.scene = scene if scene is not None else ChargerScene()
        self.x = self.scene.half - self.scene.start
        self.y = 0.0
        self.heading = 0.0
        self.left = 0.0
        self.right = 0.0
        self.time = 0.0
        self.connected = False
        self.feed = False
        self.head_angle = 0.0
        self.flags = {"cliff": False, "picked_up": False, "on_charger": False}
        self.camera = PinholeCamera(image_size, VECTOR_HFOV)
        self.image_id = 0
        self._image_cache: tuple[Any, np.ndarray] | None = None

    def inject(self, **flags: bool) -> None:
        """Set status flags (cliff, picked_up, on_charger); a cliff or a pick-up stops the
        wheels, as Vector's own reflexes do."""
        for name, value in flags.items():
            if name not in self.flags:
                raise KeyError(name)
            self.flags[name] = bool(value)
        if self.flags["cliff"] or self.flags["picked_up"]:
            self.left = self.right = 0.0

    def drive(self, left_mmps: float, right_mmps: float, duration: float) -> None:
        """Integrate the differential drive (exact arcs) for `duration`; walls stop it."""
        vl, vr = left_mmps / 1000.0, right_mmps / 1000.0
        v, w = (vl + vr) / 2.0, (vr - vl) / VECTOR_TRACK
        if abs(w) < 1e-9:
            x = self.x + v * duration * math.cos(self.heading)
            y = self.y + v * duration * math.sin(self.heading)
        else:
            radius = v / w
            heading = self.heading + w * duration
            x = self.x + radius * (math.sin(heading) - math.sin(self.heading))
            y = self.y - radius * (math.cos(heading) - math.cos(self.heading))
        self.heading = (self.heading + w * duration + math.pi) % (2 * math.pi) - math.pi
        room = self.scene.half - 0.05  # Vector's body keeps its centre 5 cm off a wall
        self.x = float(np.clip(x, -room, room))
        self.y = float(np.clip(y, -room, room))
        self.time += duration

    def render(self) -> np.ndarray:
        """Vector's camera image: floor, walls, the blue charger symbol."""
        key = (self.x, self.y, self.heading)
        if self._image_cache is not None and self._image_cache[0] == key:
            return self._image_cache[1]
        c, s = math.cos(self.heading), math.sin(self.heading)
        # Camera axes: forward (c, s, 0), right (s, -c, 0), down (0, 0, -1).
        rotation = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
        rays = self.camera.world_rays(rotation)
        half = self.scene.half
        dx, dy, dz = rays[:, 0], rays[:, 1], rays[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(dx > 0, (half - self.x) / dx, (-half - self.x) / dx)
            ty = np.where(dy > 0, (half - self.y) / dy, (-half - self.y) / dy)
            tf = np.where(dz < 0, -VECTOR_CAMERA_HEIGHT / dz, np.inf)
        tx = np.where(np.isfinite(tx) & (tx > 0), tx, np.inf)
        ty = np.where(np.isfinite(ty) & (ty > 0), ty, np.inf)
        t_wall = np.minimum(tx, ty)
        wall = t_wall < tf
        z = t_wall * dz  # the wall point's height above the camera
        above = self.scene.height - VECTOR_CAMERA_HEIGHT
        on_x = wall & (tx <= ty) & (dx > 0)
        y_hit = self.y + tx * dy
        r = self.scene.side / 2
        labels = np.where(wall, np.where(z < 0.012 - VECTOR_CAMERA_HEIGHT, 2, 1), 0)
        border = on_x & (np.abs(y_hit) <= r * 1.3) & (np.abs(z - above) <= r * 1.3)
        symbol = on_x & (np.abs(y_hit) <= r) & (np.abs(z - above) <= r)
        labels = np.where(border, 3, labels)
        labels = np.where(symbol, 4, labels)
        out = _paint(labels, VECTOR_PALETTE, self.camera.size)
        self._image_cache = (key, out)
        return out

    def sdk(self) -> types.SimpleNamespace:
        """A stand-in for the `anki_vector` module: Robot and util."""
        world = self
        return types.SimpleNamespace(
            Robot=lambda serial=None, *a, **k: SimulatedVectorRobot(world, serial),
            util=vector_util,
            exceptions=types.SimpleNamespace(VectorException=RuntimeError),
        )


@dataclass(frozen=True)
class Distance:
    distance_mm: float


@dataclass(frozen=True)
class Speed:
    speed_mmps: float


@dataclass(frozen=True)
class Angle:
    radians: float

    @property
    def degrees(self) -> float:
        return math.degrees(self.radians)


#: The parts of `anki_vector.util` the driver uses.
vector_util = types.SimpleNamespace(
    distance_mm=lambda mm: Distance(float(mm)),
    speed_mmps=lambda mmps: Speed(float(mmps)),
    degrees=lambda deg: Angle(math.radians(float(deg))),
    radians=lambda rad: Angle(float(rad)),
)


class _Motors:
    def __init__(self, world: SimulatedVector) -> None:
        self.world = world

    def set_wheel_motors(self, left_wheel_speed: float, right_wheel_speed: float,
                         left_wheel_accel: float = 0.0, right_wheel_accel: float = 0.0) -> None:
        """Drive the treads at these speeds (mm/s) until told otherwise; the simulated clock
        advances one command cycle."""
        w = self.world
        w.record("set_wheel_motors", float(left_wheel_speed), float(right_wheel_speed))
        if not w.connected:
            raise RuntimeError("Vector: not connected")
        if w.flags["cliff"] or w.flags["picked_up"]:
            w.left = w.right = 0.0
            w.time += w.cycle
            return
        w.left, w.right = float(left_wheel_speed), float(right_wheel_speed)
        w.drive(w.left, w.right, w.cycle)

    def stop_all_motors(self) -> None:
        w = self.world
        w.record("stop_all_motors")
        w.left = w.right = 0.0


class _Behavior:
    def __init__(self, world: SimulatedVector) -> None:
        self.world = world

    def drive_straight(self, distance: Distance, speed: Speed, should_play_anim: bool = True,
                       num_retries: int = 0) -> None:
        w = self.world
        w.record("drive_straight", distance.distance_mm, speed.speed_mmps)
        mmps = math.copysign(abs(speed.speed_mmps), distance.distance_mm)
        duration = abs(distance.distance_mm) / max(abs(speed.speed_mmps), 1e-9)
        w.drive(mmps, mmps, duration)
        w.left = w.right = 0.0

    def turn_in_place(self, angle: Angle, speed: Angle = Angle(0.0), accel: Angle = Angle(0.0),
                      angle_tolerance: Angle = Angle(0.0), is_absolute: bool = False,
                      num_retries: int = 0) -> None:
        w = self.world
        w.record("turn_in_place", angle.radians, is_absolute)
        target = angle.radians if is_absolute else w.heading + angle.radians
        turn = (target - w.heading + math.pi) % (2 * math.pi) - math.pi
        rate = speed.radians if speed.radians > 0 else math.radians(100.0)
        w.heading = (target + math.pi) % (2 * math.pi) - math.pi
        w.time += abs(turn) / rate
        w.left = w.right = 0.0

    def set_head_angle(self, angle: Angle, **_: Any) -> None:
        self.world.record("set_head_angle", angle.radians)
        self.world.head_angle = angle.radians

    def set_lift_height(self, height: float, **_: Any) -> None:
        self.world.record("set_lift_height", height)

    def drive_off_charger(self) -> None:
        w = self.world
        w.record("drive_off_charger")
        w.flags["on_charger"] = False


class _Status:
    def __init__(self, world: SimulatedVector) -> None:
        self.world = world

    @property
    def is_cliff_detected(self) -> bool:
        return self.world.flags["cliff"]

    @property
    def is_picked_up(self) -> bool:
        return self.world.flags["picked_up"]

    @property
    def is_on_charger(self) -> bool:
        return self.world.flags["on_charger"]

    @property
    def are_wheels_moving(self) -> bool:
        return self.world.left != 0.0 or self.world.right != 0.0


@dataclass
class SimulatedCameraImage:
    """`anki_vector.camera.CameraImage`: `raw_image` a PIL image, `image_id`."""

    raw_image: Any
    image_id: int


class _Camera:
    def __init__(self, world: SimulatedVector) -> None:
        self.world = world

    def init_camera_feed(self) -> None:
        self.world.record("init_camera_feed")
        self.world.feed = True

    def close_camera_feed(self) -> None:
        self.world.record("close_camera_feed")
        self.world.feed = False

    @property
    def image_streaming_enabled(self) -> bool:
        return self.world.feed

    @property
    def latest_image(self) -> SimulatedCameraImage:
        from PIL import Image

        w = self.world
        if not w.feed:
            raise RuntimeError("VectorCameraFeedException: the camera feed is not running")
        w.image_id += 1
        return SimulatedCameraImage(Image.fromarray(w.render()), w.image_id)


@dataclass(frozen=True)
class _Position:
    x: float
    y: float
    z: float = 0.0


@dataclass(frozen=True)
class _Rotation:
    angle_z: Angle


@dataclass(frozen=True)
class _Pose:
    position: _Position
    rotation: _Rotation


class SimulatedVectorRobot:
    """`anki_vector.Robot` over a `SimulatedVector` (millimetres, as the SDK's poses)."""

    def __init__(self, world: SimulatedVector, serial: str | None) -> None:
        self.world = world
        self.serial = serial
        self.motors = _Motors(world)
        self.behavior = _Behavior(world)
        self.status = _Status(world)
        self.camera = _Camera(world)

    def connect(self, timeout: int = 10) -> None:
        self.world.record("connect", self.serial)
        self.world.connected = True

    def disconnect(self) -> None:
        w = self.world
        w.record("disconnect")
        w.connected = False
        w.feed = False
        w.left = w.right = 0.0

    @property
    def pose(self) -> _Pose:
        w = self.world
        return _Pose(_Position(w.x * 1000.0, w.y * 1000.0), _Rotation(Angle(w.heading)))

    @property
    def pose_angle_rad(self) -> float:
        return self.world.heading

    @property
    def left_wheel_speed_mmps(self) -> float:
        return self.world.left

    @property
    def right_wheel_speed_mmps(self) -> float:
        return self.world.right

    @property
    def head_angle_rad(self) -> float:
        return self.world.head_angle
