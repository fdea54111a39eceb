"""mintime: goal-reaching reinforcement learning with minimum-time task specifications.

    >>> import mintime
    >>> env = mintime.make("reacher-hard", formulation="min-time", time_limit=1000, seed=0)

See `mintime.envs` for the tasks and `mintime.formulations` for Table 1 of the paper.
"""

from mintime.formulations import ContactReward, GuidingReward, MinimumTime
from mintime.registry import ENVS, make, register_with_gymnasium

__version__ = "0.1.0"

register_with_gymnasium()

__all__ = ["ENVS", "ContactReward", "GuidingReward", "MinimumTime", "__version__", "make"]
