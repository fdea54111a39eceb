"""The Vector driver over its simulated SDK (mintime.robots.vector_sim.SimulatedVector).

No SDK is installed: `robot="sim"` hands `VectorDevice` and `VectorCamera` an `anki_vector`
stand-in (Robot with motors / behavior / status / camera, util), so the driver's real code
runs: set_wheel_motors in mm/s, the back-off-and-turn reset, the cliff and pick-up checks, the
camera feed, disconnect. Simulated time (``realtime=False``), deterministic given the seed.
"""

from __future__ import annotations

import math
import sys
import types

import numpy as np
import pytest

from mintime.errors import UserError
from mintime.formulations import GuidingReward, MinimumTime
from mintime.robots import vector
from mintime.robots.device import RobotSafetyStop
from mintime.robots.vector_sim import VECTOR_TRACK, SimulatedVector
from tests.helpers import first_hit


def vector_device() -> tuple[vector.VectorDevice, SimulatedVector]:
    world = SimulatedVector(cycle=vector.DT)
    device = vector.VectorDevice("sim", connect_sdk=vector.simulated_sdk(world))
    device.connect()
    return device, world


def test_wheel_speeds_drive_and_turn_with_sign_and_speed() -> None:
    device, world = vector_device()
    assert world.called("set_head_angle") == 1 and world.connected
    x0, y0 = world.x, world.y
    for _ in range(10):  # 1 s straight ahead at 50 mm/s (heading 0: +x)
        device.command(np.array([50.0, 50.0]))
    assert world.calls[-1] == ("set_wheel_motors", (50.0, 50.0))
    assert (world.x - x0, world.y - y0) == pytest.approx((0.05, 0.0), abs=1e-12)
    state = device.read()
    assert state.position == pytest.approx([0.05, 0.0, 0.0], abs=1e-12)
    assert state.velocity == pytest.approx([0.05, 0.0, 0.0], abs=1e-12)
    for _ in range(10):  # 1 s turning left on the spot (counter-clockwise, + heading)
        device.command(np.array([-30.0, 30.0]))
    assert world.heading == pytest.approx(0.06 / VECTOR_TRACK, abs=1e-12)
    assert device.read().velocity[2] == pytest.approx(0.06 / VECTOR_TRACK)
    device.stop()
    assert world.calls[-1] == ("set_wheel_motors", (0.0, 0.0))
    assert (world.left, world.right) == (0.0, 0.0)
    device.close()
    device.close()
    assert world.called("disconnect") == 1 and not world.connected


def test_reset_backs_off_and_turns_to_a_random_heading() -> None:
    device, world = vector_device()
    headings = []
    for seed in range(4):
        x, y, heading = world.x, world.y, world.heading
        device.reset(np.random.default_rng(seed))
        assert world.calls[-3][0] == "drive_straight" and world.calls[-3][1][0] == -100.0
        assert world.calls[-2][0] == "turn_in_place"
        backed = math.hypot(world.x - x, world.y - y)
        assert backed == pytest.approx(0.1, abs=1e-9) or abs(world.x) >= 0.149 \
            or abs(world.y) >= 0.149  # a wall stops it
        assert device.read().position == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)
        headings.append(world.heading)
        del heading
    assert len({round(h, 3) for h in headings}) == 4


@pytest.mark.parametrize("flag, reason", [("cliff", "cliff detected"),
                                          ("picked_up", "picked up")])
def test_cliff_and_pick_up_raise_and_stop(flag: str, reason: str) -> None:
    env = vector.make(realtime=False, seed=0)
    world = env.device.device.robot.world
    env.reset()
    env.step(np.array([0.5, 0.5]))
    world.inject(**{flag: True})
    with pytest.raises(RobotSafetyStop) as stop:
        env.step(np.array([0.5, 0.5]))
    assert stop.value.reason == reason and stop.value.info["unsafe"] == reason
    assert world.calls[-1] == ("set_wheel_motors", (0.0, 0.0))
    assert (world.left, world.right) == (0.0, 0.0)
    env.close()
    assert world.called("close_camera_feed") >= 1 and not world.connected


def test_camera_and_goal() -> None:
    env = vector.make(realtime=False, seed=0)
    world = env.device.device.robot.world
    assert world.called("init_camera_feed") == 1
    obs, _info = env.reset()
    assert obs["pixels"].shape == (9, 90, 160) and obs["proprio"].shape == (6,)
    goal = env.goal
    # Facing the symbol from 8 cm: centred and large -> the goal.
    world.x, world.y, world.heading = world.scene.half - 0.08, 0.0, 0.0
    reached, distance, extra = goal(env.camera.latest().image)
    assert reached and extra["mask_fraction"] >= 0.25 and abs(extra["centre_offset"]) < 0.05
    assert distance == pytest.approx(1 - extra["image_reward"] / 4)
    # As close, turned away by 25 degrees: large but not centred.
    world.heading = math.radians(25.0)
    reached, _, extra = goal(env.camera.latest().image)
    assert not reached and abs(extra["centre_offset"]) > vector.CENTRE_TOLERANCE
    # Centred but far: too small.
    world.x, world.heading = 0.0, 0.0
    reached, _, extra = goal(env.camera.latest().image)
    assert not reached and 0 < extra["mask_fraction"] < 0.25
    env.close()


def test_formulations_run() -> None:
    rng = np.random.default_rng(0)
    env = MinimumTime(vector.make(realtime=False, seed=0), time_limit=vector.TIME_LIMIT)
    env.reset(seed=0)
    for _ in range(300):
        obs, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2))
        assert reward == -1.0 and env.observation_space.contains(obs)
        if terminated or truncated:
            env.reset()
    env.close()
    env = GuidingReward(vector.make(realtime=False, seed=0), episode_length=100)
    env.reset(seed=0)
    for _ in range(110):
        _, reward, _, truncated, _ = env.step(rng.uniform(-1, 1, 2))
        assert -1.0 <= reward <= 1.0
        if truncated:
            env.reset()
    env.close()


def test_random_policy_hits() -> None:
    """A uniform random policy reaches the goal (seed 0: after 260 steps;
    docs/robots/vector.md has the hit counts per 20K steps)."""
    env = MinimumTime(vector.make(realtime=False, seed=0), time_limit=vector.TIME_LIMIT)
    assert first_hit(env, 400, seed=0) is not None
    env.close()


def test_missing_or_unreachable_sdk_is_a_user_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "anki_vector", None)
    monkeypatch.setitem(sys.modules, "anki_vector.util", None)
    with pytest.raises(UserError, match=r"pip install mintime\[vector\]"):
        vector.make(robot="00e20100")

    class Unreachable:
        def __init__(self, *args, **kwargs) -> None:
            pass

        def connect(self, timeout: int = 10) -> None:
            raise ConnectionError("Failed to connect to Vector\nsecond line")
    fake = types.SimpleNamespace(Robot=Unreachable, util=types.SimpleNamespace())
    monkeypatch.setitem(sys.modules, "anki_vector", fake)
    monkeypatch.setitem(sys.modules, "anki_vector.util", fake.util)
    with pytest.raises(UserError) as error:
        vector.make(robot="00e20100")
    assert "cannot reach the Vector 00e20100" in str(error.value)
    assert "\n" not in str(error.value)
    with pytest.raises(UserError, match="no option"):
        vector.make(wheel_speed=3)
