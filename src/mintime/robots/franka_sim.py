"""The simulated Franka Emika Panda behind panda-python's interface (`panda_py.Panda`,
`controllers.IntegratedVelocity`, `fk`, `libfranka.RobotMode`), with the names and semantics
the driver `mintime.robots.franka` uses: its set_control calls, its state reads, its reflex
handling, its disconnect.

`SimulatedPanda`: the Panda's kinematics (Franka's published modified-DH parameters, flange
and hand offsets), a camera on the hand looking along its z axis, and a table (z = 0) with a
red bean bag (`BeanBag`, an ellipse on the table) placed at random each episode. The
joint-velocity controller (``IntegratedVelocity``) tracks its command exactly; a joint past the
Panda's hardware limits makes a reflex (``robot_mode`` kReflex, ``current_errors`` set).
``move_to_joint_position`` blocks for its duration.

With ``clock="step"`` (the default, ``robot="sim"``) every velocity command advances the
simulated clock by one command cycle (`cycle` seconds, the task's ``dt / action_repeat``), and
blocking motions advance it by their duration: runs are deterministic and faster than real
time. With ``clock="wall"`` (hosted by `mintime.robots.sim_host` for the kill tests, the task
in another process) the running controller's velocity is integrated on the wall clock
(`tick(now)`), and ``move_to_joint_position`` goes to its target at once. Nothing here imports
an SDK; with ``robot="sim"`` the driver runs its real code path against this model.

**Lost command packets** (libfranka: the 1 kHz real-time loop runs in the client's process,
inside panda-py's controller thread; when the robot's controller gets no command packets it
stops the motion with a ``communication_constraints_violation`` reflex within a few
milliseconds): hosted, the connection over which the controller was started stands for that
packet stream; when it closes (the client process exited or was killed: the kernel closes its
sockets) the world makes that reflex at once (`disconnected`: the joints stop, the mode is
kReflex). `stopped_at` is the world-clock time (``time.monotonic()`` hosted) at which the joints
last came to rest (None while moving). A hung client whose process lives on is not modelled
here: its panda-py loop would go on sending the last target (the in-process `SafeDevice`
watchdog covers a hung policy).

Test hooks: ``SimulatedPanda.inject_reflex()``; the world records the SDK calls it got in
`calls` (name, args). Tested through the driver (tests/test_robot_arms.py;
docs/robots/franka.md gives the random-policy hits).
"""

from __future__ import annotations

import math
import time
import types
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mintime.robots.sim_host import current_connection
from mintime.robots.sim_scene import CallRecorder, PinholeCamera, paint, rot_z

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
    hand[:3, :3] = rot_z(-math.pi / 4)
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


class SimulatedPanda(CallRecorder):
    """A Panda with a hand camera above a table with a bean bag: the world behind the
    panda-python fakes. `cycle`: simulated seconds per `set_control` call."""

    def __init__(self, start: Any, cycle: float = 0.04, image_size: tuple[int, int] = (90, 160),
                 hfov: float = math.radians(70.0), bag: BeanBag | None = None,
                 clock: str = "step") -> None:
        super().__init__()
        if clock not in ("step", "wall"):
            raise ValueError(f"clock must be 'step' or 'wall', got {clock!r}")
        self.clock = clock
        self.cycle = float(cycle)
        self.stopped_at: float | None = None
        #: The connection (sim_host) that started the running controller: its packet stream.
        self.owner: int | None = None
        self._wall: float | None = None
        self._segment_end: float | None = None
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

    def now(self) -> float:
        """The world's clock: simulated seconds (step); wall: ``time.monotonic()``, or inside
        `tick` the end of the stretch being integrated."""
        if self.clock == "wall":
            return self._segment_end if self._segment_end is not None else time.monotonic()
        return self.time

    def tick(self, now: float) -> None:
        """Wall clock: integrate the running controller's velocity up to `now`."""
        if self._wall is None or now <= self._wall:
            self._wall = now if self._wall is None else self._wall
            return
        duration, self._wall = now - self._wall, now
        self._segment_end = now
        try:
            if self.controller is not None and self.controller.running:
                self.advance(self.controller.velocity, duration)
            else:
                self.time += duration
        finally:
            self._segment_end = None

    def disconnected(self, connection: int) -> None:
        """A client connection closed: if it ran the controller, its command packets stop and
        the robot makes libfranka's communication_constraints_violation reflex now."""
        self.record("connection lost", connection)
        if self.controller is not None and self.owner == connection:
            if self.clock == "wall":
                self.tick(time.monotonic())
            self.inject_reflex("communication_constraints_violation")

    def _rest(self) -> None:
        moving = bool(np.any(self.dq != 0.0))
        self.dq[:] = 0.0
        if moving or self.stopped_at is None:
            self.stopped_at = self.now()

    def advance(self, velocity: np.ndarray, duration: float) -> None:
        if self.mode == RobotMode.kReflex or self.errors:
            self._rest()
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
        if np.any(self.dq != 0.0):
            self.stopped_at = None
        else:
            self._rest()

    def inject_reflex(self, error: str = "cartesian_reflex") -> None:
        """A reflex (a collision, a limit): the controller stops, the mode is kReflex."""
        self.record("reflex", error)
        self.mode = RobotMode.kReflex
        self.errors = SimulatedErrors([error])
        self._rest()
        if self.controller is not None:
            self.controller.running = False
        self.controller = None

    def draw_target(self, rng: np.random.Generator) -> None:
        self.bag.draw(rng)

    def draw_target_seeded(self, seed: int) -> None:
        """`draw_target` from a generator seeded with `seed` (a hosted world's target)."""
        self.draw_target(np.random.default_rng(int(seed)))

    def target_state(self) -> tuple[tuple[float, float], float]:
        return self.bag.centre, self.bag.angle

    def set_target_state(self, state: Any) -> None:
        centre, angle = state
        self.bag.centre = (float(centre[0]), float(centre[1]))
        self.bag.angle = float(angle)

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
        out = paint(labels, PANDA_PALETTE, self.camera.size)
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
        if w.clock == "wall":
            return  # the tick integrates it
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
        w.owner = current_connection()
        w.mode = RobotMode.kMove

    def stop_controller(self) -> None:
        w = self.world
        w.record("stop_controller")
        if w.controller is not None:
            w.controller.running = False
        w.controller = None
        w._rest()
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
        if w.clock == "step":
            w.time += float(np.max(np.abs(q - w.q))) / (2.62 * speed_factor) + 0.2
        w.q = q
        w._rest()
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
