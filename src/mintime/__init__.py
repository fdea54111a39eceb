"""mintime: goal-reaching reinforcement learning with minimum-time task specifications."""

__version__ = "0.1.0"
