"""A simulated iRobot Create 2 that speaks the Open Interface on a pseudo-terminal.

`SimulatedCreate2` opens a pty and runs a thread that reads OI commands from the master side
and answers as the robot would; the driver opens the slave side (`.port`, e.g. /dev/pts/3) with
pyserial exactly as it opens /dev/ttyUSB0, so the driver's whole serial code path runs: the
command bytes, the 15 ms sensor stream, the checksum, the resynchronisation after garbage.

The robot (`Create2World`, usable on its own):

- Differential drive: wheel base 235 mm, wheel velocities -500..500 mm/s (OI spec), integrated
  exactly along arcs. Encoders count the wheels' travel at 508.8 counts per revolution of a
  72 mm wheel (the spec's figures), also when a wheel slips against a wall.
- A rectangular room (default 1.8 m x 1.8 m, walls 0.5 m high) with green targets (the paper's
  green sticky notes, Sec. 6) on its walls and the Home Base (dock) against the south wall.
  The robot is a disc of radius 0.17 m that cannot pass through a wall; touching one with its
  front half presses the left / right bumper.
- A front camera 0.13 m ahead of the centre, 0.12 m above the floor, looking level, horizontal
  field of view 70 degrees (about a wide USB webcam's). `render(h, w)` ray-casts the room
  column by column: the targets are rectangles whose apparent size and place follow from the
  pose (perspective, exact to the pixel), walls shaded by distance with vertical seams, a
  checked floor (so that turning and driving show in the image).
- A battery (capacity 2696 mAh) drained by a base load and the wheels; Seek Dock drives the
  robot to the dock, where it charges (charging state 2, then 3 = trickle when full).
- OI modes: Start -> Passive, Safe, Full, Stop -> Off. In Safe mode a wheel drop, a cliff while
  moving forward (or turning on the spot) or a plugged-in internal charger stops the wheels and
  reverts to Passive, as the spec says; in Passive mode drive commands are ignored.

Clocks. ``clock="wall"``: the thread integrates the robot in real time and streams a frame
every 15 ms, as the robot does. The OI has no command timeout: the robot drives at the last
Drive Direct's wheel speeds until another command changes them, also when whoever wrote it
has gone (the port closed, the process killed); the simulator does the same (tested:
tests/test_robot_kill_mobile.py), which is why the driver runs a watchdog process in real
time (`mintime.robots.watchdog_process`). ``clock="step"``: the robot's time advances only by `step`
seconds per Drive Direct command (the task's control cycle; the wheels run at the new
velocities for that time) and one stream frame goes out after each, so a run is deterministic
and as fast as the host can go. In both clocks the robot's own behaviour (docking, charging)
runs on the wall clock sped up by `speedup`, since no host command paces it.

`drives` logs each Drive Direct executed: (the `time.monotonic()` at which the simulator
applied it, the left and right wheel speeds it left the robot at), so a test measures when a
stop took effect on the robot's side. Faults for tests: `inject_wheel_drop`,
`inject_cliff`, `set_battery`, `inject_garbage` (bytes on the line before the next frame),
`drop_frames` (frames not sent), `corrupt_frames` (a data byte flipped), `clear_faults`.

One simulated robot in one module (over the project's ~500 lines on purpose): the world's
physics and the OI face that drives it share one state (modes, latched faults, the stream's
clock) as the spec defines it. If it must be cut, the seam is before `SimulatedCreate2`.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import os
import select
import threading
import time
import tty
import weakref
from dataclasses import dataclass, field

import numpy as np

from mintime.robots import open_interface as oi

logger = logging.getLogger("mintime.robots")

#: Create 2's radius (its diameter is about 340 mm), m.
ROBOT_RADIUS = 0.17
WHEEL_BASE = oi.WHEEL_BASE_MM / 1000.0
#: The camera: ahead of the centre, height, horizontal field of view.
CAMERA_FORWARD = 0.13
CAMERA_HEIGHT = 0.12
CAMERA_HFOV = math.radians(70.0)
#: The green of the targets (RGB); hue 125 deg, well inside create2.GREEN_HSV.
TARGET_RGB = (60, 190, 70)
DOCK_RGB = (35, 35, 40)
#: Battery figures: capacity (mAh, what Create 2 batteries report), the loads (mA).
BATTERY_CAPACITY = 2696.0
IDLE_CURRENT = 150.0
#: mA per mm/s of wheel speed (both wheels summed): about 1 A driving at 300 mm/s.
DRIVE_CURRENT_PER_MM_S = 1.4
CHARGE_CURRENT = 1500.0
#: Seek Dock's travel speed and turn rate.
DOCK_SPEED = 0.2
DOCK_TURN_RATE = 2.0
#: Integration sub-step, s (the robot's own 15 ms cycle).
SUBSTEP = oi.STREAM_PERIOD

WALLS = ("west", "east", "south", "north")
#: The side of the default square arena, m: with it the initial random policy's hit rate is
#: close to Table 2's (docs/robots/create2.md).
ROOM_SIDE = 1.8

#: The simulators running in this process, by port (so that camera="sim" finds the renderer of
#: a simulator whose port was given as the robot).
_RUNNING: weakref.WeakValueDictionary[str, SimulatedCreate2] = weakref.WeakValueDictionary()


def running_simulator(port: str) -> SimulatedCreate2 | None:
    """The SimulatedCreate2 of this process serving `port`, if any."""
    return _RUNNING.get(str(port))


@dataclass(frozen=True)
class Patch:
    """A coloured rectangle on a wall: from `start` to `end` along it (m, from its west or
    south end), from height `bottom` to `top` (m)."""

    wall: str
    start: float
    end: float
    bottom: float
    top: float
    colour: tuple[int, int, int] = TARGET_RGB


@dataclass
class Room:
    """The arena: x in [0, width], y in [0, depth] metres; patches on the walls."""

    width: float = ROOM_SIDE
    depth: float = ROOM_SIDE
    wall_height: float = 0.5
    patches: tuple[Patch, ...] = field(
        default_factory=lambda: default_targets(ROOM_SIDE, ROOM_SIDE))
    #: The dock: centre along the south wall (x), the docked robot faces the wall.
    dock_x: float = ROOM_SIDE / 2

    def dock_pose(self) -> tuple[float, float, float]:
        return (self.dock_x, ROBOT_RADIUS + 0.01, -math.pi / 2)


def default_targets(width: float, depth: float, size: tuple[float, float] = (0.40, 0.30),
                    bottom: float = 0.0) -> tuple[Patch, ...]:
    """One green sheet of `size` (width, height, m) at the middle of the north, east and west
    walls (the south wall holds the dock), plus the dock's dark front."""
    w, h = size
    patches = [
        Patch("north", width / 2 - w / 2, width / 2 + w / 2, bottom, bottom + h),
        Patch("east", depth / 2 - w / 2, depth / 2 + w / 2, bottom, bottom + h),
        Patch("west", depth / 2 - w / 2, depth / 2 + w / 2, bottom, bottom + h),
        Patch("south", width / 2 - 0.16, width / 2 + 0.16, 0.0, 0.1, DOCK_RGB),
    ]
    return tuple(patches)


class Create2World:
    """The simulated robot's body, room, battery and camera (no I/O; not thread-safe: the
    pty server holds a lock around it)."""

    def __init__(self, room: Room | None = None, seed: int | None = 0,
                 pose: tuple[float, float, float] | None = None) -> None:
        self.room = room if room is not None else Room()
        rng = np.random.default_rng(seed)
        if pose is None:
            pose = (self.room.width / 2 + rng.uniform(-0.2, 0.2),
                    self.room.depth / 2 + rng.uniform(-0.2, 0.2), rng.uniform(-math.pi, math.pi))
        self.x, self.y, self.theta = (float(v) for v in pose)
        self.left = 0.0    # wheel velocities being driven, mm/s
        self.right = 0.0
        self.left_travel = 0.0   # wheel travel since power-on, mm
        self.right_travel = 0.0
        self.bumps = 0
        self.wheel_drop = 0
        self.cliffs = [False, False, False, False]   # left, front left, front right, right
        self.charge = 0.8 * BATTERY_CAPACITY
        self.capacity = BATTERY_CAPACITY
        self.charge_current = CHARGE_CURRENT
        self.internal_charger = False
        self.docked = False
        self.seeking_dock = False
        self.time = 0.0
        self._distance_residual = 0.0
        self._angle_residual = 0.0
        self._update_bumps()

    # -- motion ------------------------------------------------------------------------------
    def set_wheels(self, left: float, right: float) -> None:
        self.left = float(np.clip(left, -oi.MAX_WHEEL_VELOCITY, oi.MAX_WHEEL_VELOCITY))
        self.right = float(np.clip(right, -oi.MAX_WHEEL_VELOCITY, oi.MAX_WHEEL_VELOCITY))

    def advance(self, seconds: float) -> None:
        """Drive the wheels for `seconds` (in sub-steps of at most 15 ms)."""
        while seconds > 1e-12:
            h = min(SUBSTEP, seconds)
            self._substep(h)
            seconds -= h

    def _substep(self, h: float) -> None:
        self.time += h
        left, right = self.left, self.right
        current = IDLE_CURRENT + DRIVE_CURRENT_PER_MM_S * (abs(left) + abs(right))
        if self.docked:
            self.charge = min(self.capacity, self.charge + self.charge_current * h / 3600.0)
        else:
            self.charge = max(0.0, self.charge - current * h / 3600.0)
        if self.wheel_drop:   # a lifted wheel spins in the air; the body does not move
            self.left_travel += left * h
            self.right_travel += right * h
            self._distance_residual += 0.5 * (left + right) * h
            return
        dl, dr = left * h / 1000.0, right * h / 1000.0
        self.left_travel += left * h
        self.right_travel += right * h
        self._distance_residual += 0.5 * (left + right) * h
        self._angle_residual += math.degrees((dr - dl) / WHEEL_BASE)
        d = 0.5 * (dl + dr)
        dtheta = (dr - dl) / WHEEL_BASE
        if abs(dtheta) < 1e-9:
            nx = self.x + d * math.cos(self.theta)
            ny = self.y + d * math.sin(self.theta)
        else:   # exact arc of radius d / dtheta
            radius = d / dtheta
            nx = self.x + radius * (math.sin(self.theta + dtheta) - math.sin(self.theta))
            ny = self.y - radius * (math.cos(self.theta + dtheta) - math.cos(self.theta))
        self.theta = _wrap(self.theta + dtheta)
        r = ROBOT_RADIUS
        self.x = min(max(nx, r), self.room.width - r)
        self.y = min(max(ny, r), self.room.depth - r)
        if self.docked and math.hypot(self.x - self.room.dock_pose()[0],
                                      self.y - self.room.dock_pose()[1]) > 0.02:
            self.docked = False
        self._update_bumps()

    def _update_bumps(self) -> None:
        """Bumpers: the front half touching a wall; contact left of the heading presses the
        left bumper, right of it the right one, dead ahead both."""
        bumps = 0
        r = ROBOT_RADIUS + 1e-3
        contacts = []
        if self.x <= r:
            contacts.append(math.pi)
        if self.x >= self.room.width - r:
            contacts.append(0.0)
        if self.y <= r:
            contacts.append(-math.pi / 2)
        if self.y >= self.room.depth - r:
            contacts.append(math.pi / 2)
        for normal in contacts:
            rel = _wrap(normal - self.theta)
            if abs(rel) < math.radians(80):
                if rel > math.radians(-10):
                    bumps |= oi.BUMP_LEFT
                if rel < math.radians(10):
                    bumps |= oi.BUMP_RIGHT
        self.bumps = bumps

    def seek_dock_step(self, h: float) -> None:
        """Seek Dock's own driving for `h` seconds: turn towards the dock, drive, face it."""
        gx, gy, gtheta = self.room.dock_pose()
        self.left = self.right = 0.0
        dx, dy = gx - self.x, gy - self.y
        distance = math.hypot(dx, dy)
        self.time += h
        self.charge = max(0.0, self.charge - (IDLE_CURRENT + 400.0) * h / 3600.0)
        if distance > 1e-3:
            heading = math.atan2(dy, dx)
            turn = _wrap(heading - self.theta)
            if abs(turn) > 1e-3:
                self.theta = _wrap(self.theta + math.copysign(min(abs(turn), DOCK_TURN_RATE * h),
                                                              turn))
                return
            step = min(distance, DOCK_SPEED * h)
            self.x += step * dx / distance
            self.y += step * dy / distance
            self.left_travel += 1000 * step
            self.right_travel += 1000 * step
            return
        turn = _wrap(gtheta - self.theta)
        if abs(turn) > 1e-3:
            self.theta = _wrap(self.theta + math.copysign(min(abs(turn), DOCK_TURN_RATE * h), turn))
            return
        self.x, self.y, self.theta = gx, gy, gtheta
        self.seeking_dock = False
        self.docked = True
        self._update_bumps()
        logger.debug("simulated Create 2: docked")

    def charge_step(self, h: float) -> None:
        self.time += h
        if self.docked:
            self.charge = min(self.capacity, self.charge + self.charge_current * h / 3600.0)

    # -- sensors -------------------------------------------------------------------------------
    @property
    def battery(self) -> float:
        return self.charge / self.capacity

    def charging_state(self) -> int:
        if not (self.docked or self.internal_charger):
            return oi.ChargingState.NOT_CHARGING
        if self.charge >= 0.99 * self.capacity:
            return oi.ChargingState.TRICKLE_CHARGING
        return oi.ChargingState.FULL_CHARGING

    def packet_values(self, mode: int, consume: bool = True) -> dict[int, int]:
        """Every packet's value now; `consume` resets the distance and angle counters (they
        report the change since the last report)."""
        distance = int(self._distance_residual)
        angle = int(self._angle_residual)
        if consume:
            self._distance_residual -= distance
            self._angle_residual -= angle
        sources = ((oi.SOURCE_INTERNAL_CHARGER if self.internal_charger else 0)
                   | (oi.SOURCE_HOME_BASE if self.docked else 0))
        charging = self.charging_state() != oi.ChargingState.NOT_CHARGING
        current = (self.charge_current if charging and self.charge < self.capacity else
                   -(IDLE_CURRENT + DRIVE_CURRENT_PER_MM_S * (abs(self.left) + abs(self.right))))
        values = {packet_id: 0 for packet_id in oi.PACKETS}
        values.update({
            7: self.bumps | self.wheel_drop,
            9: int(self.cliffs[0]), 10: int(self.cliffs[1]),
            11: int(self.cliffs[2]), 12: int(self.cliffs[3]),
            19: distance, 20: angle,
            21: int(self.charging_state()),
            22: int(13000 + 3500 * self.battery),
            23: int(current),
            24: 25,
            25: int(self.charge), 26: int(self.capacity),
            34: sources, 35: int(mode),
            41: int(self.right), 42: int(self.left),
            39: int(0.5 * (self.left + self.right)),
            43: round(self.left_travel / oi.MM_PER_COUNT),
            44: round(self.right_travel / oi.MM_PER_COUNT),
        })
        return values

    # -- camera ------------------------------------------------------------------------------
    def camera_pose(self) -> tuple[float, float, float]:
        return (self.x + CAMERA_FORWARD * math.cos(self.theta),
                self.y + CAMERA_FORWARD * math.sin(self.theta), self.theta)

    def render(self, height: int, width: int,
               pose: tuple[float, float, float] | None = None) -> np.ndarray:
        """The front camera's RGB uint8 (height, width, 3) image."""
        return render_room(self.room, pose if pose is not None else self.camera_pose(),
                           height, width)


def render_room(room: Room, camera: tuple[float, float, float], height: int,
                width: int) -> np.ndarray:
    """Ray-cast `room` from a level pinhole camera at (x, y, heading) and CAMERA_HEIGHT."""
    cx, cy, heading = camera
    tan_h = math.tan(CAMERA_HFOV / 2)
    tan_v = tan_h * height / width
    focal = (height / 2) / tan_v
    u = (2 * np.arange(width) + 1) / width - 1          # -1 left .. 1 right
    phi = -np.arctan(u * tan_h)                          # ray angle from the heading, CCW +
    angle = heading + phi
    dx, dy = np.cos(angle), np.sin(angle)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.stack([
            np.where(dx < 0, (0.0 - cx) / dx, np.inf),                 # west, x = 0
            np.where(dx > 0, (room.width - cx) / dx, np.inf),          # east
            np.where(dy < 0, (0.0 - cy) / dy, np.inf),                 # south, y = 0
            np.where(dy > 0, (room.depth - cy) / dy, np.inf),          # north
        ])
    wall = np.argmin(t, axis=0)
    dist = np.maximum(t[wall, np.arange(width)], 1e-3)
    hx, hy = cx + dist * dx, cy + dist * dy
    along = np.where(wall < 2, hy, hx)
    depth = dist * np.cos(phi)                           # along the optical axis

    def row(h: np.ndarray | float) -> np.ndarray:
        return height / 2 - (np.asarray(h) - CAMERA_HEIGHT) * focal / depth

    # Each pixel gets a class: 0 background (above the walls), 1 / 2 the floor's two checker
    # tones, 3 the wall, 4 + k patch k; each class has a colour per column (a palette), and the
    # image is one gather from it.
    rows = np.arange(height)[:, None] + 0.5
    classes = np.zeros((height, width), dtype=np.intp)
    below = rows[:, 0] > height / 2
    if below.any():   # the floor: a checker of 0.25 m squares, seen in perspective
        ground = CAMERA_HEIGHT * focal / (rows[below] - height / 2)   # (n, 1), on the axis
        reach = ground / np.cos(phi)
        checker = (np.floor((cx + reach * dx) / 0.25) + np.floor((cy + reach * dy) / 0.25)) % 2
        classes[below] = 1 + checker.astype(np.intp)
    top, bottom = row(room.wall_height), row(0.0)
    classes[(rows >= top) & (rows < bottom)] = 3
    palette = np.empty((4 + len(room.patches), width, 3), dtype=np.float64)
    palette[0] = (205.0, 205.0, 212.0)
    palette[1] = (100.0, 84.0, 70.0)
    palette[2] = (120.0, 100.0, 82.0)
    # The walls: a tone per wall, darker with distance, a seam every 0.3 m.
    tones = np.array([(175.0, 165.0, 150.0), (160.0, 166.0, 172.0), (172.0, 168.0, 158.0),
                      (166.0, 160.0, 170.0)])
    shade = 1.0 / (1.0 + 0.35 * depth)
    palette[3] = tones[wall] * (0.55 + 0.6 * shade)[:, None]
    palette[3, (along / 0.3) % 1.0 < 0.04] *= 0.8
    tint = (0.75 + 0.35 * shade)[:, None]
    for k, patch in enumerate(room.patches):
        columns = (wall == WALLS.index(patch.wall)) & (along >= patch.start) & (along <= patch.end)
        palette[4 + k] = np.asarray(patch.colour, dtype=np.float64)[None, :] * tint
        if columns.any():
            inside = columns & (rows >= row(patch.top)) & (rows < row(patch.bottom))
            classes[inside] = 4 + k
    palette = np.clip(palette, 0, 255).astype(np.uint8)
    return palette[classes, np.arange(width)[None, :]]


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


# -- the Open Interface server on a pty ----------------------------------------------------------
class SimulatedCreate2:
    """A Create 2 answering the Open Interface on a pseudo-terminal (see the module docstring).

    >>> sim = SimulatedCreate2(clock="step", step=0.045, seed=0)
    >>> sim.port            # doctest: +SKIP
    '/dev/pts/5'
    >>> sim.close()
    """

    def __init__(self, *, clock: str = "wall", step: float = 0.045, seed: int | None = 0,
                 room: Room | None = None, pose: tuple[float, float, float] | None = None,
                 speedup: float = 1.0, battery: float = 0.8,
                 charge_current: float = CHARGE_CURRENT) -> None:
        if clock not in ("wall", "step"):
            raise ValueError(f"clock must be 'wall' or 'step', got {clock!r}")
        self.clock = clock
        self.step = float(step)
        self.speedup = float(speedup)
        self.world = Create2World(room, seed, pose)
        self.world.charge = float(battery) * self.world.capacity
        self.world.charge_current = float(charge_current)
        self.mode = oi.OIMode.OFF
        self.stream_ids: tuple[int, ...] = ()
        self.stream_paused = False
        self.frames_sent = 0
        self.commands: list[int] = []    # opcodes received, in order (for tests)
        #: (monotonic time applied, left, right) of each Drive Direct executed (the newest).
        self.drives: collections.deque[tuple[float, float, float]] = collections.deque(
            maxlen=10000)
        self._lock = threading.RLock()
        self._pending = bytearray()
        self._garbage = bytearray()
        self._drop = 0
        self._corrupt = 0
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        tty.setraw(self._master)
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        _RUNNING[self.port] = self
        self._running = True
        self._thread = threading.Thread(target=self._run, name="SimulatedCreate2", daemon=True)
        self._thread.start()

    # -- faults and inspection -----------------------------------------------------------------
    def inject_wheel_drop(self, left: bool = True, right: bool = False) -> None:
        with self._lock:
            self.world.wheel_drop = ((oi.WHEEL_DROP_LEFT if left else 0)
                                     | (oi.WHEEL_DROP_RIGHT if right else 0))
            self._apply_safety()

    def inject_cliff(self, which: str = "front_left") -> None:
        names = ("left", "front_left", "front_right", "right")
        if which not in names:
            raise ValueError(f"cliff must be one of {names}, got {which!r}")
        with self._lock:
            self.world.cliffs[names.index(which)] = True
            self._apply_safety()

    def set_battery(self, fraction: float) -> None:
        with self._lock:
            self.world.charge = float(fraction) * self.world.capacity

    def inject_garbage(self, data: bytes) -> None:
        """Write `data` on the line just before the next stream frame."""
        with self._lock:
            self._garbage += data

    def drop_frames(self, count: int = 1) -> None:
        with self._lock:
            self._drop += int(count)

    def corrupt_frames(self, count: int = 1) -> None:
        with self._lock:
            self._corrupt += int(count)

    def clear_faults(self) -> None:
        with self._lock:
            self.world.wheel_drop = 0
            self.world.cliffs = [False] * 4
            self.world.internal_charger = False
            self._garbage.clear()
            self._drop = self._corrupt = 0

    def drive_log(self) -> list[tuple[float, float, float]]:
        """A copy of `drives` (thread-safe)."""
        with self._lock:
            return list(self.drives)

    def pending_bytes(self) -> int:
        """Bytes of a command received but not yet complete (the OI waits for the rest)."""
        with self._lock:
            return len(self._pending)

    def pose(self) -> tuple[float, float, float]:
        with self._lock:
            return (self.world.x, self.world.y, self.world.theta)

    def render(self, height: int = 120, width: int = 160) -> np.ndarray:
        """The front camera's image of the current pose (thread-safe)."""
        with self._lock:
            camera = self.world.camera_pose()
        return render_room(self.world.room, camera, height, width)

    def close(self) -> None:
        """Stop the thread and close the pty (idempotent)."""
        if not self._running:
            return
        self._running = False
        if _RUNNING.get(self.port) is self:
            del _RUNNING[self.port]
        self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> SimulatedCreate2:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the server thread -------------------------------------------------------------------
    def _run(self) -> None:
        last = time.monotonic()
        next_frame = last + oi.STREAM_PERIOD
        while self._running:
            timeout = max(0.0, min(0.005, next_frame - time.monotonic()))
            try:
                readable, _, _ = select.select([self._master], [], [], timeout)
            except (OSError, ValueError):
                break
            if readable:
                try:
                    data = os.read(self._master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:   # EIO: nobody holds the slave side right now
                    data = b""
                    time.sleep(0.005)
                if data:
                    with self._lock:
                        self._pending += data
                        self._handle_commands()
            now = time.monotonic()
            elapsed, last = now - last, now
            with self._lock:
                autonomous = self._autonomous()
                if self.clock == "wall" and not autonomous:
                    self.world.advance(elapsed if self._drives() else 0.0)
                    if not self._drives():
                        self.world.charge_step(elapsed)
                    self._apply_safety()
                elif autonomous:
                    self._autonomous_step(elapsed * self.speedup)
                periodic = self.clock == "wall" or autonomous
                if now >= next_frame:
                    next_frame += oi.STREAM_PERIOD
                    if next_frame < now:
                        next_frame = now + oi.STREAM_PERIOD
                    if periodic:
                        self._send_frame()

    def _drives(self) -> bool:
        return self.mode in (oi.OIMode.SAFE, oi.OIMode.FULL)

    def _autonomous(self) -> bool:
        """The robot acts on its own: seeking the dock or charging while Passive."""
        w = self.world
        return w.seeking_dock or (self.mode == oi.OIMode.PASSIVE and w.docked)

    def _autonomous_step(self, seconds: float) -> None:
        w = self.world
        while seconds > 1e-9:
            h = min(SUBSTEP, seconds)
            if w.seeking_dock:
                w.seek_dock_step(h)
            else:
                w.charge_step(h)
            seconds -= h

    def _apply_safety(self) -> None:
        """Safe mode's reflexes (spec, "Safe mode")."""
        w = self.world
        if self.mode != oi.OIMode.SAFE:
            return
        v = 0.5 * (w.left + w.right)
        omega = abs(w.right - w.left) / oi.WHEEL_BASE_MM
        moving = abs(w.left) + abs(w.right) > 0
        forwardish = v > 0 or abs(v) < ROBOT_RADIUS * 1000 * omega
        if w.wheel_drop or (any(w.cliffs) and moving and forwardish) or w.internal_charger:
            w.set_wheels(0, 0)
            self.mode = oi.OIMode.PASSIVE
            logger.debug("simulated Create 2: safety reflex, now Passive")

    def _write(self, data: bytes) -> None:
        # Nobody reading (the buffer full, or the slave side closed): the bytes are lost, as
        # on a real line.
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._master, data)

    def _send_frame(self) -> None:
        if not self.stream_ids or self.stream_paused or self.mode == oi.OIMode.OFF:
            return
        values = self.world.packet_values(self.mode)
        frame = bytearray(oi.encode_stream_frame(self.stream_ids, values))
        self.frames_sent += 1
        if self._garbage:
            self._write(bytes(self._garbage))
            self._garbage.clear()
        if self._drop:
            self._drop -= 1
            return
        if self._corrupt:
            self._corrupt -= 1
            frame[3] ^= 0x5A
        self._write(bytes(frame))

    def _handle_commands(self) -> None:
        buf = self._pending
        while buf:
            opcode = buf[0]
            if opcode in oi.VARIABLE_LENGTH_COMMANDS:
                if len(buf) < 2:
                    return
                if opcode == oi.Opcode.SONG:
                    if len(buf) < 3:
                        return
                    size = 3 + 2 * buf[2]
                else:
                    size = 2 + buf[1]
            elif opcode in oi.COMMAND_DATA_BYTES:
                size = 1 + oi.COMMAND_DATA_BYTES[opcode]
            else:
                del buf[:1]    # not an opcode: the robot ignores it
                continue
            if len(buf) < size:
                return
            command = bytes(buf[:size])
            del buf[:size]
            self._execute(command)

    def _execute(self, command: bytes) -> None:
        opcode, data = command[0], command[1:]
        self.commands.append(opcode)
        w = self.world
        if opcode == oi.Opcode.START:
            if self.mode == oi.OIMode.OFF:
                self.mode = oi.OIMode.PASSIVE
            return
        if self.mode == oi.OIMode.OFF:
            return      # before Start (or after Stop) the OI ignores commands
        if opcode == oi.Opcode.SAFE:
            w.seeking_dock = False
            self.mode = oi.OIMode.SAFE
            w.set_wheels(0, 0)
            self._apply_safety()
        elif opcode == oi.Opcode.FULL:
            w.seeking_dock = False
            self.mode = oi.OIMode.FULL
            w.set_wheels(0, 0)
        elif opcode == oi.Opcode.STOP:
            w.set_wheels(0, 0)
            self.mode = oi.OIMode.OFF
            self.stream_ids = ()
        elif opcode == oi.Opcode.POWER:
            w.set_wheels(0, 0)
            self.mode = oi.OIMode.PASSIVE
        elif opcode == oi.Opcode.SEEK_DOCK:
            w.set_wheels(0, 0)
            self.mode = oi.OIMode.PASSIVE
            if not w.docked:
                w.seeking_dock = True
        elif opcode == oi.Opcode.DRIVE_DIRECT:
            right = int.from_bytes(data[0:2], "big", signed=True)
            left = int.from_bytes(data[2:4], "big", signed=True)
            if self._drives():
                w.set_wheels(left, right)
                self._apply_safety()
                self.drives.append((time.monotonic(), w.left, w.right))
            if self.clock == "step" and self._drives():
                w.advance(self.step)
                self._apply_safety()
                self._send_frame()
            elif self.clock == "step":
                self._send_frame()   # ignored in Passive; still one frame per cycle
        elif opcode == oi.Opcode.DRIVE:
            velocity = int.from_bytes(data[0:2], "big", signed=True)
            radius = int.from_bytes(data[2:4], "big", signed=True)
            if self._drives():
                w.set_wheels(*_drive_to_wheels(velocity, radius))
                self._apply_safety()
        elif opcode == oi.Opcode.STREAM:
            ids = tuple(data[1:])
            try:
                oi.expand(ids)
            except ValueError:
                return
            self.stream_ids = ids
            self.stream_paused = False
            self._send_frame()
        elif opcode == oi.Opcode.PAUSE_RESUME_STREAM:
            self.stream_paused = data[0] == 0
            if not self.stream_paused:
                self._send_frame()
        elif opcode in (oi.Opcode.SENSORS, oi.Opcode.QUERY_LIST):
            ids = tuple(data) if opcode == oi.Opcode.SENSORS else tuple(data[1:])
            try:
                reply = oi.encode_values(ids, w.packet_values(self.mode))
            except (ValueError, KeyError):
                return
            self._write(reply)
        # LEDs, Song, Play, Motors and the rest are accepted and have no simulated effect.


def _drive_to_wheels(velocity: int, radius: int) -> tuple[float, float]:
    """Drive (137)'s velocity and radius as (left, right) wheel velocities."""
    half = oi.WHEEL_BASE_MM / 2
    if radius in (oi.RADIUS_STRAIGHT, -32768):
        return float(velocity), float(velocity)
    if radius == oi.RADIUS_TURN_CLOCKWISE:
        return float(velocity), float(-velocity)
    if radius == oi.RADIUS_TURN_COUNTER_CLOCKWISE:
        return float(-velocity), float(velocity)
    return velocity * (radius - half) / radius, velocity * (radius + half) / radius


__all__ = ["Create2World", "Patch", "Room", "SimulatedCreate2", "default_targets",
           "render_room", "running_simulator"]
