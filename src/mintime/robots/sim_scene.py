"""What the simulated robots (`ur5_sim`, `franka_sim`, `vector_sim`) share: a pinhole camera
cast against planes (square pixels, NumPy only, a few hundred microseconds for a 90 x 160
image), the image of a labelled scene, a rotation, the record of the SDK calls a simulated
robot got (for tests), and a task's view of a world hosted by `mintime.robots.sim_host`
(`hosted_world`, `HostedTarget`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mintime.errors import UserError
from mintime.robots import sim_host
from mintime.runtime import one_line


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


def paint(labels: np.ndarray, palette: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The RGB image (H, W, 3) of per-pixel labels (indices into `palette`, (n, 3) uint8)."""
    return palette[labels].reshape(size[0], size[1], 3)


def rot_z(a: float) -> np.ndarray:
    """The rotation by `a` (rad) about z."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


class CallRecorder:
    """The SDK calls a world got, for tests: `calls` is a list of (name, args)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...]]] = []

    def record(self, name: str, *args: Any) -> None:
        self.calls.append((name, args))
        if len(self.calls) > 10_000:
            del self.calls[:5_000]

    def called(self, name: str) -> int:
        return sum(1 for n, _ in self.calls if n == name)


def hosted_world(address: str, robot: str) -> sim_host.Remote:
    """The simulated world served at `address` (``simhost://HOST:PORT``), or a UserError."""
    try:
        return sim_host.connect(address)
    except (OSError, ValueError) as error:
        raise UserError(f"cannot reach the simulated {robot} at {address}: "
                        f"{one_line(error)}") from None


class HostedTarget:
    """The target of a hosted world: `draw(rng)` draws it on the host from a seed taken from
    `rng` (a generator cannot cross the socket); its state is the world's
    (``target_state`` / ``set_target_state``)."""

    def __init__(self, world: sim_host.Remote) -> None:
        self.world = world

    def draw(self, rng: np.random.Generator) -> None:
        self.world.draw_target_seeded(int(rng.integers(2**62)))

    def get_state(self) -> Any:
        return self.world.target_state()

    def set_state(self, state: Any) -> None:
        self.world.set_target_state(state)
