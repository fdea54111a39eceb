"""Goal-reaching environments (GoalEnvs) and the catalogue that builds them.

Importing this package changes nothing in the process: MuJoCo's GL backend (MUJOCO_GL, read
when mujoco is first imported) is the caller's choice; the `mintime` CLI makes it EGL on a
Linux machine without a display, a script sets it before it imports mintime.
"""

from mintime.envs.base import GoalEnv
from mintime.envs.registry import ENVS, EnvSpec, get_spec, make

__all__ = ["ENVS", "EnvSpec", "GoalEnv", "get_spec", "make"]
