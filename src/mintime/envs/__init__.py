"""Goal-reaching environments (GoalEnvs) and the catalogue that builds them."""

import os
import sys

# Headless rendering by default on Linux without a display (EGL; Mesa renders on the CPU).
# MuJoCo picks its GL backend when it is first imported, and every module here that imports it
# is imported after this package's __init__; a MUJOCO_GL already set is respected.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")


from mintime.envs.base import GoalEnv
from mintime.envs.registry import ENVS, EnvSpec, get_spec, make

__all__ = ["ENVS", "EnvSpec", "GoalEnv", "get_spec", "make"]
