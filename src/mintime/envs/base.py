"""The GoalEnv contract: physics and a goal test, nothing else.

A GoalEnv is a `gymnasium.Env` whose `step` reports whether the goal is reached; it never
terminates or truncates by itself and its native reward is not used. Rewards, termination and
time limits are the job of a formulation (`mintime.formulations`).

- `step(action)` returns `info["goal_reached"]` (bool) and `info["goal_distance"]` (float).
- `reset(options={"keep_goal": True})` re-randomises the agent and keeps the goal exactly;
  a plain `reset()` draws a new goal.
- `get_state()` / `set_state(state)` capture everything needed to continue the env exactly
  (physics, goal, random number generator), for checkpoints.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np


class GoalEnv(gym.Env):
    """Base class of mintime's goal-reaching environments."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    #: Options the constructor accepts, with their defaults (listed by `mintime envs`).
    options: ClassVar[dict[str, Any]] = {}

    def goal_reached(self) -> bool:
        """The goal test in the current state."""
        raise NotImplementedError

    def goal_distance(self) -> float:
        """Distance from the agent to the goal in the current state (used by guiding rewards)."""
        raise NotImplementedError

    def get_state(self) -> dict[str, Any]:
        """Everything needed to continue this env exactly: a picklable dict."""
        raise NotImplementedError

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a state returned by `get_state`."""
        raise NotImplementedError

    def _info(self) -> dict[str, Any]:
        return {"goal_reached": self.goal_reached(), "goal_distance": self.goal_distance()}


def keep_goal_requested(options: dict[str, Any] | None) -> bool:
    """Whether a `reset(options=...)` asks to keep the current goal."""
    return bool(options) and bool(options.get("keep_goal", False))


def check_action(action: Any, shape: tuple[int, ...]) -> np.ndarray:
    """Return the action as a float64 array of `shape`, or raise ValueError."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"action must have shape {shape}, got {a.shape}")
    return a
