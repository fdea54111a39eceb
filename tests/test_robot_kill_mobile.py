"""The mobile robots stop when the process running their task dies (issue 14, physical safety).

The Create 2's Open Interface and the Vector's SDK have no command timeout: a robot whose
policy process is SIGKILLed drives on at its last wheel speeds (the simulators model that, and
the first tests here show it). The drivers therefore start, in real time, a separate watchdog
process (`mintime.robots.watchdog_process`) with its own connection to the robot. The kill
tests run the simulated robot in this process on the wall clock, the task in a child process
(``python -c``, a constant forward policy, camera ``file:`` of one PNG), wait until the wheels
move under the policy, SIGKILL the child and measure on the simulator's side: the monotonic
time at which the simulator applied the stop, against the monotonic time just before the kill.
The bound is two control periods (`WATCHDOG_CYCLES`); the wait for the check itself is
generous (a busy machine delays the test, not the stop).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("serial")
cv2 = pytest.importorskip("cv2")

from mintime.errors import UserError  # noqa: E402
from mintime.robots import create2, vector  # noqa: E402
from mintime.robots import open_interface as oi  # noqa: E402
from mintime.robots.create2 import Create2, PortStopper  # noqa: E402
from mintime.robots.create2_sim import SimulatedCreate2  # noqa: E402
from mintime.robots.safety import WATCHDOG_CYCLES  # noqa: E402
from mintime.robots.sim_host import SimHost, close_remote  # noqa: E402
from mintime.robots.vector_sim import SimulatedVector  # noqa: E402
from mintime.robots.watchdog_process import WatchdogProcess  # noqa: E402
from tests.helpers import wait_for  # noqa: E402

#: The child: the task against the robot at argv[1], a constant forward policy, forever.
CREATE2_CHILD = """
import sys
import numpy as np
from mintime.robots import create2
env = create2.make(robot=sys.argv[1], realtime=True, camera="file:" + sys.argv[2],
                   image_size=(30, 40), frame_stack=1, seed=0)
env.reset()
watchdog = getattr(env.device.device, "watchdog", None)
print("stepping", watchdog.pid if watchdog is not None else 0, flush=True)
while True:
    env.step(np.array([0.5, 0.5]))
"""


def end(child, watchdog: int | None) -> None:
    """Leave no process behind: the task's child and, if still there, its watchdog."""
    if child.poll() is None:
        child.kill()
        child.wait()
    if watchdog and not gone(watchdog):
        os.kill(watchdog, signal.SIGKILL)


def gone(pid: int) -> bool:
    """Whether process `pid` has exited (a zombie nobody reaped counts as exited)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (FileNotFoundError, ProcessLookupError):
        return True


def speeds_since(sim: SimulatedCreate2, n: int) -> list[tuple[float, float]]:
    """The (left, right) wheel speeds of the Drive Directs the simulator applied after its
    first `n`."""
    return [(left, right) for _, left, right in sim.drive_log()[n:]]


def image_dir(tmp_path: Path) -> Path:
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "0.png"), np.full((30, 40, 3), 90, dtype=np.uint8))
    return folder


def start_child(code: str, *args: str, tmp_path: Path) -> tuple[subprocess.Popen, int]:
    """The task's process; returns it and its watchdog's pid (0: none) once it steps."""
    log = open(tmp_path / "child.err", "w")   # noqa: SIM115 (closed by the caller's finally)
    child = subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE,
                             stderr=log, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    log.close()
    assert child.stdout is not None
    line = child.stdout.readline()
    if not line.startswith("stepping"):
        child.kill()
        child.wait()
        raise AssertionError(f"the task did not start: {(tmp_path / 'child.err').read_text()}")
    return child, int(line.split()[1])


def kill(child: subprocess.Popen) -> float:
    """SIGKILL `child`; the monotonic time just before."""
    killed_at = time.monotonic()
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    return killed_at


# -- the Create 2 --------------------------------------------------------------------------------
@pytest.fixture
def sim():
    s = SimulatedCreate2(clock="wall", seed=3, pose=(0.9, 0.5, math.pi / 2))
    yield s
    s.close()


def test_the_simulated_create2_drives_on_after_its_writer_disappears(sim):
    """The OI spec: Drive Direct holds until the next command; nothing times out. A writer that
    sends one and vanishes (its port closed, as when its process dies) leaves the robot
    driving on the wall clock."""
    fd = os.open(sim.port, os.O_WRONLY | os.O_NOCTTY)
    os.write(fd, oi.start() + oi.safe() + oi.drive_direct(100, 100))
    os.close(fd)
    wait_for(lambda: (sim.world.left, sim.world.right) == (100, 100), timeout=10)
    y = sim.pose()[1]
    wait_for(lambda: sim.pose()[1] > y + 0.03, timeout=10, what="the robot to drive on")
    assert (sim.world.left, sim.world.right) == (100, 100)


def test_the_watchdogs_stop_is_not_swallowed_by_a_half_written_command(sim):
    """A writer killed inside a command leaves the OI waiting for its data bytes; the
    watchdog's stop (`stop_after_any`) still stops the robot, for every cut of every multi-byte
    command the driver writes, while a plain Drive Direct 0 0 would be eaten as data."""
    writer = os.open(sim.port, os.O_WRONLY | os.O_NOCTTY)
    stopper = PortStopper(sim.port)
    try:
        os.write(writer, oi.start() + oi.safe())
        cuts = [oi.drive_direct(123, -77)[:k] for k in range(1, 5)]
        cuts += [oi.pause_resume_stream(True)[:1], oi.leds(4, 0, 255)[:2]]
        for cut in cuts:
            os.write(writer, oi.drive_direct(100, 100))
            wait_for(lambda: (sim.world.left, sim.world.right) == (100, 100), timeout=10)
            os.write(writer, cut)
            stopper.stop()
            wait_for(lambda: not sim.pending_bytes() and sim.drive_log()[-1][1:] == (0, 0),
                     timeout=10, what=f"a stop after {list(cut)}")
            assert (sim.world.left, sim.world.right) == (0, 0)
        # What the padding is for: a plain stop after [145, 0, 100] completes that command
        # (right 100, left 0x9100 clipped to -500) and the robot spins.
        os.write(writer, oi.drive_direct(0, 100)[:3])
        os.write(writer, oi.drive_direct(0, 0))
        wait_for(lambda: not sim.pending_bytes() and sim.drive_log()[-1][1] != 0, timeout=10)
        assert (sim.world.left, sim.world.right) == (-500, 100)
    finally:
        stopper.close()
        os.close(writer)


def test_a_hung_policy_is_stopped_after_its_timeout_and_a_command_rearms(sim, capfd):
    # A timeout longer than the driver's 2 cycles (the kill test checks those), so that a
    # busy machine cannot stall this test's own command-then-stop past it.
    timeout = 0.3
    device = Create2(sim.port, watchdog=timeout)
    device.connect()
    try:
        for _ in range(2):            # each silence while moving: one stop
            seen = len(sim.drive_log())
            sent = time.monotonic()
            device.command(np.array([80.0, 80.0]))
            wait_for(lambda n=seen: speeds_since(sim, n) == [(80, 80), (0, 0)], timeout=10,
                     what="the command, then the watchdog's stop")
            assert sim.drive_log()[-1][0] - sent >= timeout   # not before the silence ended
        device.command(np.array([80.0, 80.0]))
        device.stop()                 # a stop rests it: nothing moves, nothing to watch
        time.sleep(3 * timeout)       # (the absence of a stop takes a wait to show)
        err = capfd.readouterr().err
        assert err.count("no command for") == 2, err
        assert device.unsafe(device.read()) is None
    finally:
        device.close()
    watchdog = device.watchdog
    assert watchdog is not None and watchdog.process is not None
    assert watchdog.process.returncode == 0          # a clean close ends it ...
    assert "stopped" not in capfd.readouterr().err   # ... without a stop after the close
    assert sim.mode == oi.OIMode.OFF


def test_a_watchdog_that_ended_is_unsafe(sim):
    device = Create2(sim.port, watchdog=0.09)
    device.connect()
    try:
        assert device.watchdog is not None and device.watchdog.process is not None
        device.watchdog.process.kill()
        device.watchdog.process.wait()
        device.command(np.array([50.0, 50.0]))
        reason = device.unsafe(device.read())
        assert reason is not None and "watchdog process" in reason
    finally:
        device.close()


def test_a_watchdog_that_cannot_open_its_connection_is_a_one_line_user_error(tmp_path):
    missing = str(tmp_path / "ttyUSB7")
    with pytest.raises(UserError) as error:
        WatchdogProcess("mintime.robots.create2:PortStopper", {"port": missing}, 0.09,
                        name="Create 2").start()
    assert "ttyUSB7" in str(error.value) and "\n" not in str(error.value)


def test_sigkill_of_the_create2_task_stops_the_robot_within_two_cycles(sim, tmp_path):
    child, watchdog = start_child(CREATE2_CHILD, sim.port, str(image_dir(tmp_path)),
                                  tmp_path=tmp_path)
    try:
        begun = len(sim.drive_log())
        wait_for(lambda: any(left > 0 and right > 0
                             for _, left, right in sim.drive_log()[begun:]),
                 timeout=60, what="the policy to drive the robot", process=child)
        killed_at = kill(child)
        wait_for(lambda: (sim.world.left, sim.world.right) == (0, 0), timeout=30,
                 what="the robot to stop after the kill (it drives on)")
        stop = next(t for t, left, right in sim.drive_log()
                    if t >= killed_at and (left, right) == (0, 0))
        assert stop - killed_at <= WATCHDOG_CYCLES * create2.DT, stop - killed_at
        # The watchdog exits after its stop (no orphan), and nothing moves the robot again.
        wait_for(lambda: gone(watchdog), timeout=30, what="the watchdog process to exit")
        assert all((left, right) == (0, 0) for t, left, right in sim.drive_log() if t >= stop)
        assert (sim.world.left, sim.world.right) == (0, 0)
    finally:
        end(child, watchdog)


# -- the Vector ----------------------------------------------------------------------------------
VECTOR_CHILD = """
import sys
import numpy as np
from mintime.robots import vector
env = vector.make(robot=sys.argv[1], realtime=True, camera="file:" + sys.argv[2],
                  image_size=(30, 40), frame_stack=1, backoff=0, seed=0)
env.reset()
watchdog = getattr(env.device.device, "watchdog", None)
print("stepping", watchdog.pid if watchdog is not None else 0, flush=True)
while True:
    env.step(np.array([0.5, 0.5]))
"""


@pytest.fixture
def vector_host():
    world = SimulatedVector(cycle=vector.DT, image_size=(30, 40), clock="wall")
    with SimHost(world) as host:
        yield world, host


def wheels(world: SimulatedVector, host: SimHost) -> tuple[float, float]:
    with host.lock:
        return world.left, world.right


def test_a_simulated_vector_whose_connection_is_lost_drives_on(vector_host):
    """No motor timeout (the SDK documents none): a connection that drops without a
    disconnect leaves the wheels turning, on the wall clock."""
    world, host = vector_host
    sdk = vector.sim_host_sdk(host.address)("sim")
    sdk.robot.motors.set_wheel_motors(40.0, 40.0)
    close_remote(sdk.root)
    wait_for(lambda: world.lost == 1, timeout=10)
    with host.lock:
        x = world.x
    wait_for(lambda: world.x > x + 0.01, timeout=10, what="the Vector to drive on")
    assert wheels(world, host) == (40.0, 40.0)


def test_sigkill_of_the_vector_task_stops_the_robot_within_two_cycles(vector_host, tmp_path):
    world, host = vector_host
    child, watchdog = start_child(VECTOR_CHILD, host.address, str(image_dir(tmp_path)),
                                  tmp_path=tmp_path)
    try:
        wait_for(lambda: min(wheels(world, host)) > 0, timeout=60,
                 what="the policy to drive the robot", process=child)
        killed_at = kill(child)
        wait_for(lambda: wheels(world, host) == (0.0, 0.0), timeout=30,
                 what="the robot to stop after the kill (it drives on)")
        with host.lock:
            log = list(world.wheel_log)
        stop = next(t for t, left, right in log if t >= killed_at and (left, right) == (0, 0))
        assert stop - killed_at <= WATCHDOG_CYCLES * vector.DT, stop - killed_at
        assert world.called("stop_all_motors") == 1     # the watchdog's, on its own connection
        wait_for(lambda: gone(watchdog), timeout=30, what="the watchdog process to exit")
        wait_for(lambda: host.connections == 0, timeout=30)
        assert wheels(world, host) == (0.0, 0.0)
    finally:
        end(child, watchdog)


def test_a_clean_close_of_the_vector_task_ends_its_watchdog_without_a_stop(vector_host,
                                                                          tmp_path, capfd):
    world, host = vector_host
    env = vector.make(robot=host.address, realtime=True, camera=f"file:{image_dir(tmp_path)}",
                      image_size=(30, 40), frame_stack=1, backoff=0, seed=0)
    watchdog = env.device.device.watchdog
    assert watchdog is not None and watchdog.process is not None
    env.reset()
    env.step(np.array([0.5, 0.5]))
    env.close()
    assert watchdog.process.returncode == 0
    assert world.called("stop_all_motors") == 0 and "stopped" not in capfd.readouterr().err
    wait_for(lambda: host.connections == 0, timeout=30)
    assert wheels(world, host) == (0.0, 0.0)
