"""Goal-reaching environments (GoalEnvs) and the catalogue that builds them."""

from mintime.envs.base import GoalEnv
from mintime.envs.registry import ENVS, EnvSpec, get_spec, make

__all__ = ["ENVS", "EnvSpec", "GoalEnv", "get_spec", "make"]
