"""A GoalEnv whose goal test follows a script, for testing formulations exactly."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from mintime.envs.base import GoalEnv, keep_goal_requested


class ScriptedGoalEnv(GoalEnv):
    """The goal is reached at the steps (counted since the last reset) listed in `hits`.

    `goal` is a number drawn anew at every reset that does not keep the goal, so tests can see
    whether a reset kept it. `distance` is what `goal_distance` reports.
    """

    def __init__(self, hits: set[int] | None = None, distance: float = 0.5) -> None:
        self.hits = hits or set()
        self.distance = distance
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.goal = 0.0
        self.steps_since_reset = 0
        self.resets: list[bool] = []  # keep_goal flag of every reset

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        keep = keep_goal_requested(options)
        self.resets.append(keep)
        if not keep:
            self.goal = float(self.np_random.uniform())
        self.steps_since_reset = 0
        return self._observation(), self._info()

    def step(self, action):
        self.steps_since_reset += 1
        info = self._info()
        return self._observation(), 0.0, False, False, info

    def goal_reached(self) -> bool:
        return self.steps_since_reset in self.hits

    def goal_distance(self) -> float:
        return self.distance

    def _observation(self) -> np.ndarray:
        return np.array([self.goal, self.steps_since_reset], dtype=np.float32)

    def get_state(self) -> dict[str, Any]:
        return {"goal": self.goal, "steps": self.steps_since_reset}

    def set_state(self, state: dict[str, Any]) -> None:
        self.goal, self.steps_since_reset = state["goal"], state["steps"]
