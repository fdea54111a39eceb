"""The arm stops when the process running its task is SIGKILLed (issue 14, physical safety).

Each test hosts the simulated arm outside the task's process (`mintime.robots.sim_host`, threads
of this test process, the wall clock), runs the task in a child process (``robot=simhost://...``,
``realtime=True``, a constant joint velocity), waits until the arm moves, SIGKILLs the child and
then waits (generously: the machine may be busy) until the arm is at rest. The bound is on the
device's side: the world's `stopped_at`, the ``time.monotonic()`` at which its joints came to
rest as the simulated controller reckons it (for the UR5: the RTDE watchdog's deadline, the last
kick plus its timeout; for the Franka: when the host saw the connection close), must lie within
`WATCHDOG_CYCLES` control periods of the kill. The device model, not the test's speed, decides.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np

from mintime.robots.franka import DT as FRANKA_DT
from mintime.robots.franka import HOME as FRANKA_HOME
from mintime.robots.franka_sim import SimulatedPanda
from mintime.robots.safety import WATCHDOG_CYCLES
from mintime.robots.sim_host import SimHost, close_remote, connect
from mintime.robots.ur5 import DT as UR5_DT
from mintime.robots.ur5 import HOME as UR5_HOME
from mintime.robots.ur5_sim import SimulatedUR5
from tests.helpers import wait_for

SMALL = (24, 32)
#: The child: the task against the hosted arm, in real time, one joint moving at a constant
#: speed (slow enough to stay clear of the joint limits for many seconds).
CHILD = """
import sys
import numpy as np
from mintime.robots.{module} import make
from mintime.robots.device import RobotSafetyStop
task = make(robot=sys.argv[1], realtime=True, image_size={size}, workspace=False, seed=0,
            dt={dt})
task.reset()
action = np.zeros(task.action_space.shape, dtype=np.float32)
action[0] = 0.1
while True:
    try:
        task.step(action)
    except RobotSafetyStop:  # a starved loop let the controller's watchdog halt it: go on
        task.reset(options={{"keep_goal": True}})
"""
#: The task's control period in the kill tests: longer than the paper's 40 ms so that a busy
#: machine rarely starves the child's loop past the watchdog's 2 cycles before the kill (the
#: child recovers if it does); the bound checked is 2 of these periods.
PERIOD = 0.1


def _child(module: str, address: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    code = CHILD.format(module=module, size=SMALL, dt=PERIOD)
    return subprocess.Popen([sys.executable, "-c", code, address], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _kill_while_moving(host: SimHost, world: object, module: str, velocity: str,
                       command: str, period: float) -> tuple[float, float]:
    """Run the task in a child, SIGKILL it while the arm moves (after 5 `command` calls);
    (the kill's monotonic time, the world's `stopped_at`) once the arm is at rest."""
    child = _child(module, host.address)
    killed = 0.0

    def kill_when_moving() -> bool:
        nonlocal killed
        with host.lock:  # moving at the kill: the world holds still while the lock is held
            if (world.called(command) < 5  # type: ignore[attr-defined]
                    or world.stopped_at is not None  # type: ignore[attr-defined]
                    or not np.any(np.abs(getattr(world, velocity)) > 1e-3)):
                return False
            killed = time.monotonic()
            os.kill(child.pid, signal.SIGKILL)
            return True
    try:
        wait_for(kill_when_moving, 120.0, "the arm to move", process=child)
        child.wait(timeout=60)
        assert child.returncode == -signal.SIGKILL

        def at_rest() -> bool:
            with host.lock:
                return (world.stopped_at is not None  # type: ignore[attr-defined]
                        and not np.any(getattr(world, velocity)))
        wait_for(at_rest, 10.0 + 50 * period, "the arm to stop after the kill")
        with host.lock:
            return killed, float(world.stopped_at)  # type: ignore[attr-defined]
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        if child.stderr is not None:
            child.stderr.close()


def test_ur5_stops_within_two_cycles_when_the_task_process_is_killed() -> None:
    world = SimulatedUR5(UR5_HOME, cycle=UR5_DT, image_size=SMALL, clock="wall")
    with SimHost(world) as host:
        killed, stopped = _kill_while_moving(host, world, "ur5", "qd", "speedJ", PERIOD)
        with host.lock:
            halted = world.halted_at
            running = world.program_running
    # The controller's watchdog halted the script (nothing else stops a killed client's arm).
    assert halted == stopped and not running
    assert stopped - killed <= WATCHDOG_CYCLES * PERIOD, (stopped - killed)


def test_franka_stops_within_two_cycles_when_the_task_process_is_killed() -> None:
    world = SimulatedPanda(FRANKA_HOME, cycle=FRANKA_DT, image_size=SMALL, clock="wall")
    with SimHost(world) as host:
        killed, stopped = _kill_while_moving(host, world, "franka", "dq", "set_control", PERIOD)
        with host.lock:
            errors = list(world.errors.active)
    assert errors == ["communication_constraints_violation"]
    assert stopped - killed <= WATCHDOG_CYCLES * PERIOD, (stopped - killed)


def test_the_sim_host_serves_plain_data_and_reports_a_closed_connection() -> None:
    """Through the host: the Panda's SDK stand-in (handles, arrays, dataclass snapshots,
    errors); closing the connection that started the controller makes the lost-packet reflex,
    closing another one does not."""
    world = SimulatedPanda(FRANKA_HOME, cycle=FRANKA_DT, image_size=SMALL, clock="wall")
    with SimHost(world) as host:
        other = connect(host.address)
        root = connect(host.address)
        sdk = root.sdk()
        panda = sdk.Panda("simhost")
        state = panda.get_state()
        assert isinstance(state.q, list) and not state.current_errors
        assert sdk.libfranka.RobotMode.kReflex == 4
        assert sdk.fk(np.asarray(FRANKA_HOME)).shape == (4, 4)
        assert root.render().shape == (*SMALL, 3)
        controller = sdk.controllers.IntegratedVelocity()
        panda.start_controller(controller)
        controller.set_control(np.full(7, 0.01))
        wait_for(lambda: bool(np.any(np.asarray(panda.get_state().dq) != 0.0)), 60.0,
                 "the hosted arm to move")
        try:
            panda.start_controller(object())  # not plain data: refused on this side
        except TypeError as error:
            assert "plain data" in str(error)
        else:
            raise AssertionError("an object crossed the socket")
        try:
            root.__getattr__("__class__")  # only public names are served
        except AttributeError:
            pass
        else:
            raise AssertionError("the host served a private name")
        try:
            other.sdk().__getattr__("_private")
        except AttributeError as error:
            assert "public" in str(error)
        else:
            raise AssertionError("the host served a private name")
        close_remote(other)
        wait_for(lambda: host.connections == 1, 60.0, "the other connection to close")
        with host.lock:
            assert not world.errors and np.any(world.dq != 0.0)
        close_remote(root)
        wait_for(lambda: host.connections == 0, 60.0, "the connection to close")
        with host.lock:
            assert world.errors.active == ["communication_constraints_violation"]
            assert np.all(world.dq == 0.0) and world.stopped_at is not None
