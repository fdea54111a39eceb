"""Goal-reaching environments (GoalEnvs): physics and the goal test, nothing else. The
catalogue that builds them by name, under a formulation, is `mintime.registry`.

Importing this package changes nothing in the process: MuJoCo's GL backend (MUJOCO_GL, read
when mujoco is first imported) is the caller's choice; the `mintime` CLI makes it EGL on a
Linux machine without a display, a script sets it before it imports mintime.
"""

from mintime.envs.base import GoalEnv

__all__ = ["GoalEnv"]
