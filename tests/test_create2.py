"""create-reacher: the Open Interface codec, the pty simulator and the pyserial driver.

Everything runs for real except the robot: the simulator (`SimulatedCreate2`) answers on a
pseudo-terminal, the driver (`Create2`) opens its slave side with pyserial, the threads are
real threads. The protocol tests compare against bytes worked out by hand from iRobot's
Create 2 Open Interface specification (written out in each test).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time

import numpy as np
import pytest

serial = pytest.importorskip("serial")

from mintime.errors import UserError  # noqa: E402
from mintime.formulations import MinimumTime  # noqa: E402
from mintime.robots import create2  # noqa: E402
from mintime.robots import open_interface as oi  # noqa: E402
from mintime.robots.create2 import GREEN_HSV, Create2, make  # noqa: E402
from mintime.robots.create2_sim import (  # noqa: E402
    ROOM_SIDE,
    Create2World,
    SimulatedCreate2,
    running_simulator,
)
from mintime.robots.device import RobotSafetyStop  # noqa: E402
from tests.helpers import wait_for  # noqa: E402

SMALL = (60, 80)   # a smaller image keeps the task tests fast; the goal is a fraction


# -- the Open Interface, by hand ------------------------------------------------------------------
def test_command_bytes_match_the_spec():
    assert oi.start() == bytes([128])
    assert oi.safe() == bytes([131])
    assert oi.full() == bytes([132])
    assert oi.seek_dock() == bytes([143])
    assert oi.stop() == bytes([173])
    # Drive Direct: [145][right hi][right lo][left hi][left lo]. Right 250 = 0x00FA;
    # left -100 = 0xFF9C (two's complement).
    assert oi.drive_direct(left=-100, right=250) == bytes([145, 0x00, 0xFA, 0xFF, 0x9C])
    assert oi.drive_direct(0, 0) == bytes([145, 0, 0, 0, 0])
    assert oi.drive_direct(500, -500) == bytes([145, 0xFE, 0x0C, 0x01, 0xF4])
    # The spec's Drive example: -200 mm/s (0xFF38) on a 500 mm radius (0x01F4).
    assert oi.drive(-200, 500) == bytes([137, 255, 56, 1, 244])
    assert oi.drive(100, oi.RADIUS_STRAIGHT) == bytes([137, 0, 100, 0x7F, 0xFF])
    assert oi.stream([29, 13]) == bytes([148, 2, 29, 13])
    assert oi.query_list([7, 43]) == bytes([149, 2, 7, 43])
    assert oi.sensors(7) == bytes([142, 7])
    assert oi.pause_resume_stream(False) == bytes([150, 0])
    assert oi.pause_resume_stream(True) == bytes([150, 1])
    assert oi.leds(4, 0, 255) == bytes([139, 4, 0, 255])
    assert oi.song(0, [(60, 32)]) == bytes([140, 0, 1, 60, 32])
    for bad in (501, -501, float("nan")):
        with pytest.raises(ValueError):
            oi.drive_direct(bad, 0)
    with pytest.raises(ValueError):
        oi.stream([99])


def test_packet_sizes_and_groups_match_the_spec():
    # The spec's group sizes: 0 = packets 7..26 in 26 bytes, 6 = 7..42 in 52, 100 = 7..58 in
    # 80, 101 = 43..58 in 28, 5 = 35..42 in 12.
    assert oi.data_size([0]) == 26
    assert oi.data_size([6]) == 52
    assert oi.data_size([100]) == 80
    assert oi.data_size([101]) == 28
    assert oi.data_size([5]) == 12
    assert [oi.PACKETS[i].size for i in (7, 19, 20, 21, 22, 23, 25, 26, 35, 43)] == \
        [1, 2, 2, 1, 2, 2, 2, 2, 1, 2]
    # Distance -200 mm = 0xFF38; voltage 15000 mV = 0x3A98; the charging state byte 2.
    values = oi.decode_values([19, 22, 21], bytes([0xFF, 0x38, 0x3A, 0x98, 2]))
    assert values == {"distance": -200, "voltage": 15000, "charging_state": 2}
    # An encoder passing 32767 rolls over to -32768 (spec, packets 43/44).
    assert oi.encoder_delta(-32768 + 5, 32767 - 5) == 11
    assert oi.encoder_delta(10, 20) == -10
    assert math.pi * 72 / 508.8 == pytest.approx(oi.MM_PER_COUNT)


def test_stream_frame_by_hand():
    # Stream packets 29 (value 537 = 0x0219) and 13 (0): [19][5][29][2][25][13][0][checksum],
    # n = 5 bytes between n and the checksum; 19+5+29+2+25+13+0 = 93, so the checksum is 163.
    expected = bytes([19, 5, 29, 2, 25, 13, 0, 163])
    assert oi.encode_stream_frame([29, 13], {29: 537, 13: 0}) == expected
    assert oi.checksum(expected[:-1]) == 163
    assert sum(expected) % 256 == 0
    parser = oi.StreamParser([29, 13])
    assert parser.frame_size == 8
    frames = [f for b in expected for f in parser.feed(bytes([b]), 1.0)]   # byte by byte
    assert len(frames) == 1
    assert frames[0].values == {"cliff_front_left_signal": 537, "virtual_wall": 0}
    assert frames[0].time == 1.0


def test_parser_resynchronises_after_garbage_corruption_and_loss():
    ids = create2.STREAM_PACKETS
    parser = oi.StreamParser(ids)
    good = [oi.encode_stream_frame(ids, {**dict.fromkeys(oi.PACKETS, 0), 43: k, 25: 1000 + k})
            for k in range(5)]
    corrupted = bytearray(good[1])
    corrupted[5] ^= 0xFF                       # a flipped data byte: the checksum fails
    # A false header inside garbage: 19 and the right length byte, then nonsense.
    fake = bytes([19, parser.frame_size - 3, 7, 1, 2, 3])
    noise = bytes(np.random.default_rng(0).integers(0, 256, 200, dtype=np.uint8))
    stream = (noise + good[0] + fake + bytes(corrupted) + good[2][:10])   # frame 2 cut off
    stream += good[3] + bytes([19, 19, 0]) + good[4]
    frames = []
    for start in range(0, len(stream), 7):     # in pieces of 7 bytes
        frames += parser.feed(stream[start:start + 7])
    counts = [f["left_encoder_counts"] for f in frames]
    assert counts[-3:] == [0, 3, 4] and counts.count(1) == 0 and counts.count(2) == 0
    assert parser.bad_frames >= 1 and parser.discarded > 200
    assert all(f["battery_charge"] == 1000 + f["left_encoder_counts"] for f in frames)


# -- the simulator and the driver -----------------------------------------------------------------
@pytest.fixture
def sim():
    s = SimulatedCreate2(clock="wall", seed=3, pose=(1.0, 1.0, 0.0))
    yield s
    s.close()


@pytest.fixture
def robot(sim):
    device = Create2(sim.port, frame_timeout=0.5)
    device.connect()
    yield device
    device.close()


def test_the_driver_connects_and_streams(sim, robot):
    assert sim.commands[:3] == [oi.Opcode.START, oi.Opcode.SAFE, oi.Opcode.STREAM]
    start = robot.frames
    time.sleep(0.2)
    # A frame every 15 ms: about 13 in 0.2 s (a loaded machine may deliver fewer).
    assert 5 <= robot.frames - start <= 16
    state = robot.read()
    assert state.flags["oi_mode"] == oi.OIMode.SAFE
    assert state.flags["battery"] == pytest.approx(0.8, abs=0.01)
    assert not state.flags["wheel_drop"] and not state.flags["cliff"]
    assert time.monotonic() - state.time < 0.1
    assert robot.unsafe(state) is None


def test_drive_direct_moves_the_robot_and_stop_stops_it(sim, robot):
    robot.command(np.array([100.0, 100.0]))         # forward: both encoders count up
    time.sleep(0.3)
    state = robot.read()
    x, y, theta = sim.pose()
    assert state.position[0] > 0.015 and state.position[1] > 0.015
    assert state.velocity.tolist() == [0.1, 0.1]
    assert x > 1.015 and abs(y - 1.0) < 1e-6 and abs(theta) < 1e-6
    robot.command(np.array([-100.0, 100.0]))        # left back, right forward: turn left
    before = robot.read().position
    time.sleep(0.3)
    after = robot.read().position
    assert after[0] < before[0] and after[1] > before[1]
    assert sim.pose()[2] > 0.15                     # counter-clockwise
    robot.stop()
    wait_for(lambda: sim.world.left == 0 and sim.world.right == 0, timeout=2.0)
    time.sleep(0.05)
    resting = robot.read().position
    time.sleep(0.1)
    assert np.array_equal(robot.read().position, resting)
    assert robot.read().velocity.tolist() == [0.0, 0.0]


def test_the_driver_survives_garbage_corrupted_and_dropped_frames(sim, robot):
    time.sleep(0.05)
    sim.inject_garbage(bytes([19, robot.parser.frame_size - 3, 7, 0, 9]) + bytes(range(256)))
    sim.corrupt_frames(2)
    sim.drop_frames(2)
    robot.command(np.array([50.0, 50.0]))
    time.sleep(0.25)
    assert robot.parser.bad_frames >= 2 and robot.parser.discarded >= 256
    # Frames kept coming after the faults and still agree with the simulator.
    seen = robot.frames
    wait_for(lambda: robot.frames >= seen + 3, timeout=2.0)
    state = robot.read()
    assert state.velocity.tolist() == [0.05, 0.05]
    assert state.flags["oi_mode"] == oi.OIMode.SAFE
    robot.stop()


def test_sync_mode_survives_a_dropped_frame(stepped):
    device = Create2(stepped.port, sync=True, frame_timeout=0.1)
    device.connect()
    try:
        device.command(np.array([100.0, 100.0]))
        first = device.read().position
        stepped.drop_frames(1)
        device.command(np.array([100.0, 100.0]))          # its frame is lost: a timeout
        assert device.missed_frames == 1
        device.command(np.array([100.0, 100.0]))          # the next one is answered
        assert device.missed_frames == 1
        # Two more commands of 45 ms at 100 mm/s since `first`: 9 mm on each wheel.
        assert device.read().position - first == pytest.approx([0.009, 0.009], abs=0.001)
    finally:
        device.close()


def test_query_list_and_sensors_answer_on_the_line(sim):
    with serial.Serial(sim.port, oi.BAUD_RATE, timeout=0.5) as port:
        port.write(oi.start() + oi.safe())
        port.write(oi.query_list([35, 26]))        # mode (1 byte), capacity (2 bytes)
        reply = port.read(3)
        assert oi.decode_values([35, 26], reply) == {"oi_mode": 2, "battery_capacity": 2696}
        port.write(oi.sensors(7))
        assert port.read(1) == bytes([0])           # no bump, no wheel drop


def test_unreachable_port_is_a_one_line_user_error(tmp_path):
    with pytest.raises(UserError) as error:
        Create2(str(tmp_path / "ttyUSB9")).connect()
    assert "ttyUSB9" in str(error.value) and "\n" not in str(error.value)
    master, slave = os.openpty()      # a port that exists but where no robot answers
    try:
        with pytest.raises(UserError, match="no sensor stream"):
            Create2(os.ttyname(slave), connect_timeout=0.2).connect()
    finally:
        os.close(master)
        os.close(slave)
    with pytest.raises(UserError, match="no option"):
        make(robot="sim", wheel_speed=3)
    with pytest.raises(UserError, match="max_speed"):
        make(robot="sim", max_speed=900)
    with pytest.raises(UserError, match="room"):
        make(robot="sim", room=0.5)
    with pytest.raises(UserError, match="camera 'sim' needs"):
        make(robot=str(tmp_path / "ttyUSB9"))


def test_close_stops_pauses_and_closes_the_interface(sim):
    device = Create2(sim.port)
    device.connect()
    device.command(np.array([80.0, 80.0]))
    device.close()
    device.close()                                  # idempotent
    wait_for(lambda: sim.mode == oi.OIMode.OFF, timeout=2.0)
    assert sim.commands[-3:] == [oi.Opcode.DRIVE_DIRECT, oi.Opcode.PAUSE_RESUME_STREAM,
                                 oi.Opcode.STOP]
    assert sim.world.left == 0 and sim.world.right == 0


def test_the_camera_sees_the_target_grow_as_the_robot_drives_up():
    middle = ROOM_SIDE / 2     # the north wall's target is centred at x = middle
    far = Create2World(pose=(middle, ROOM_SIDE - 1.4, math.pi / 2)).render(120, 160)
    near = Create2World(pose=(middle, ROOM_SIDE - 0.45, math.pi / 2)).render(120, 160)
    away = Create2World(pose=(middle, ROOM_SIDE - 0.45, -math.pi / 2)).render(120, 160)
    fractions = [float(GREEN_HSV.mask(image).mean()) for image in (far, near, away)]
    assert 0.02 < fractions[0] < 0.2 <= fractions[1]
    assert fractions[2] == 0.0
    # Turned a little to the left, the target moves to the right of the image.
    turned = Create2World(pose=(middle, middle, math.pi / 2 + 0.3)).render(120, 160)
    columns = np.nonzero(GREEN_HSV.mask(turned).any(axis=0))[0]
    assert columns.mean() > 80


# -- the task --------------------------------------------------------------------------------------
@pytest.fixture
def stepped():
    s = SimulatedCreate2(clock="step", step=create2.DT, seed=5)
    yield s
    s.close()


def test_wheel_drop_and_cliff_stop_the_robot_and_raise(stepped):
    env = make(robot=stepped.port, realtime=False, image_size=SMALL, seed=0)
    try:
        env.reset()
        env.step(np.array([1.0, 1.0]))
        stepped.inject_wheel_drop(left=True)
        with pytest.raises(RobotSafetyStop) as stop:
            env.step(np.array([1.0, 1.0]))
        assert "wheel drop (left wheel)" in stop.value.reason
        assert stop.value.info["unsafe"] == stop.value.reason
        assert stepped.world.left == 0 and stepped.world.right == 0
        assert stepped.mode == oi.OIMode.PASSIVE          # the robot's own Safe-mode reflex
        with pytest.raises(RobotSafetyStop, match="wheel drop"):
            env.reset()                                   # still lifted: no manoeuvre
        stepped.clear_faults()
        env.reset()                                       # back in Safe mode, manoeuvred
        assert stepped.mode == oi.OIMode.SAFE
        env.step(np.array([0.5, 0.5]))
        stepped.inject_cliff("front_right")
        with pytest.raises(RobotSafetyStop, match=r"cliff sensor \(front_right\)"):
            env.step(np.array([0.5, 0.5]))
        assert stepped.world.left == 0 and stepped.world.right == 0
    finally:
        env.close()


def test_low_battery_docks_and_waits_until_charged(caplog):
    sim = SimulatedCreate2(clock="step", step=create2.DT, seed=1, battery=0.12, speedup=50.0,
                           charge_current=1e6)
    try:
        env = make(robot=sim.port, realtime=False, image_size=SMALL, seed=0)
        with caplog.at_level(logging.INFO, logger="mintime.robots"):
            started = time.monotonic()
            env.reset()
            waited = time.monotonic() - started
        messages = " | ".join(r.getMessage() for r in caplog.records)
        assert "seeking the dock" in messages and "docked" in messages
        assert "charged to" in messages and "driving off the dock" in messages
        assert oi.Opcode.SEEK_DOCK in sim.commands
        state = env.device.read()
        assert state.flags["battery"] >= 0.9
        assert not state.flags["home_base"] and state.flags["oi_mode"] == oi.OIMode.SAFE
        assert env.device.device.docks == 1
        assert waited < 10
        env.step(np.array([0.2, 0.2]))                  # and learning goes on
        env.close()
    finally:
        sim.close()


def test_min_time_random_policy_reaches_the_green_target(stepped):
    """A uniform random policy under MinimumTime(time_limit=333) for 700 steps: it reaches the
    goal, more than once, each time some way into a sub-episode (seeded: reproducible)."""
    env = MinimumTime(make(robot=stepped.port, realtime=False, image_size=SMALL, seed=0),
                      time_limit=create2.TIME_LIMIT, reset_penalty=20)
    rng = np.random.default_rng(1)
    try:
        obs, _ = env.reset(seed=0)
        assert obs["pixels"].shape == (9, *SMALL) and obs["proprio"].shape == (4,)
        hits, timeouts, lengths, sub = 0, 0, [], 0
        for _ in range(700):
            obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 2))
            sub += 1
            assert reward == -1.0
            if terminated:
                hits += 1
                assert info["mask_fraction"] >= create2.CREATE_REACHER_FRACTION
                lengths.append(info["task_episode"]["length"])
                assert info["task_episode"]["timeouts"] == timeouts
                assert sub > 5                        # not a start on the goal
                timeouts, sub = 0, 0
                env.reset()                           # a new task episode
            elif truncated:
                timeouts += 1
                sub = 0
                env.reset()                           # the same task episode, goal kept
        assert hits >= 2, f"{hits} hits in 700 steps"
        assert all(0 < n <= 700 + 20 * 3 for n in lengths)
        assert env.unwrapped.device.device.missed_frames == 0
    finally:
        env.close()


def test_stepped_runs_are_reproducible():
    def run() -> list[np.ndarray]:
        env = make(robot="sim", realtime=False, image_size=SMALL, seed=4)
        rng = np.random.default_rng(2)
        out = [env.reset(seed=4)[0]["proprio"]]
        out += [env.step(rng.uniform(-1, 1, 2))[0]["proprio"] for _ in range(30)]
        out.append(env.render())
        env.close()
        return out

    first, second = run(), run()
    assert all(np.array_equal(a, b) for a, b in zip(first, second, strict=True))


def test_robot_sim_starts_its_simulator_and_close_stops_it():
    threads = threading.active_count()
    env = make(robot="sim", realtime=True, image_size=SMALL, seed=0)
    port = env.device.device.port
    sim = running_simulator(port)
    assert sim is not None and sim.clock == "wall"
    env.reset()
    for _ in range(5):        # real time: 45 ms per step, paced
        env.step(np.array([0.3, 0.3]))
    assert env.overruns <= 2
    env.close()
    assert running_simulator(port) is None and not sim._thread.is_alive()
    wait_for(lambda: threading.active_count() <= threads, timeout=2.0)
