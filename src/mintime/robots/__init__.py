"""Robot tasks (issue 8): SenseAct's split of a *device* (the communicator that talks to one
robot) from the *task* (the GoalEnv), with a camera pipeline and a safety layer between them.

- `mintime.robots.device`: `RobotState`, the `Device` protocol, `RobotSafetyStop`.
- `mintime.robots.camera`: `Frame`, the `Camera` protocol, `OpenCVCamera`, `FileCamera`,
  `SyntheticCamera`, `make_camera`.
- `mintime.robots.safety`: `SafetyLimits`, `WorkspaceBox`, `Watchdog`, `SafeDevice`.
- `mintime.robots.task`: `RobotTask` (the one task class every robot uses), `MaskGoalTest`,
  the `Target` protocol.

The per-robot modules (create2, ur5, franka, vector) provide a device on the robot's SDK or
protocol and `make(**options) -> RobotTask`; each robot's simulated device is beside it
(`create2_sim`, `ur5_sim`, `franka_sim`, `vector_sim`; what the last three share, the pinhole
camera of a simulated scene, is `sim_scene`; `sim_host` serves a simulated world on loopback
so that a task in another process drives it, as the kill tests need). Nothing here imports a
robot SDK or OpenCV at import time: both are optional extras. `import mintime` imports none of
this package: the registry imports a robot's module when its env is made. See
docs/robots/README.md.
"""

from mintime.robots.camera import (
    Camera,
    CameraTimeout,
    FileCamera,
    Frame,
    OpenCVCamera,
    SyntheticCamera,
    make_camera,
)
from mintime.robots.device import Device, RobotSafetyStop, RobotState
from mintime.robots.safety import SafeDevice, SafetyLimits, Watchdog, WorkspaceBox
from mintime.robots.task import MaskGoalTest, RobotTask, Target

__all__ = [
    "Camera", "CameraTimeout", "Device", "FileCamera", "Frame", "MaskGoalTest", "OpenCVCamera",
    "RobotSafetyStop", "RobotState", "RobotTask", "SafeDevice", "SafetyLimits",
    "SyntheticCamera", "Target", "Watchdog", "WorkspaceBox", "make_camera",
]
