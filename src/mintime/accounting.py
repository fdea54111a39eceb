"""The minimum-time formulation's accounting, once: the step costs and the reset penalty.

The paper's minimum-time task (Sec. 3): reward -1 every step; the task episode lasts until the
goal is reached, across any number of timeouts; a sub-episode that runs `time_limit` steps
without the goal is a timeout, after which the agent is reset keeping the goal, and each reset
is charged `reset_penalty` steps in the task episode's return and length. The paper's example:
time limit 100, reset penalty 20, three timeouts, then the goal in 25 steps: return -385,
length 385.

`MinimumTimeAccount` keeps it for `lanes` independent runs at once (arrays over lanes; one env
is one lane): the open task episode of each lane, its sub-episode, and the run's totals (the
`steps` counter, env steps plus reset penalties, on which `mintime train --steps` and the hit
diagnostic's budget count). The minimum-time formulation (`mintime.formulations.MinimumTime`),
the evaluation's minimum-time scoring (`mintime.evaluate`) and the target-hit diagnostic
(`mintime.hits`) all book through it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mintime.values import integer

Lanes = Any  # an index of the lane axis: an int array, a boolean mask, a slice


class MinimumTimeAccount:
    """Minimum-time bookkeeping of `lanes` runs (arrays of shape (lanes,), int64).

    The open task episode: `env_steps`, `timeouts`, and from them `length` (env steps + reset
    penalties) and `returns` (``-length``). The open sub-episode: `sub_episode_steps`. The
    run: `total_env_steps`, `total_timeouts`, `goals` (task episodes that reached the goal)
    and from them `steps` (env steps + reset penalties).

    `record` books env steps and says which lanes reached the goal (terminated) and which
    timed out (truncated); `reset` books what a reset does (a goal-keeping one opens a
    sub-episode, any other a task episode too).
    """

    def __init__(self, time_limit: int, reset_penalty: int, lanes: int = 1) -> None:
        self.time_limit = integer("time_limit", time_limit, 1)
        self.reset_penalty = integer("reset_penalty", reset_penalty, 0)
        self.lanes = integer("lanes", lanes, 1)
        zeros = np.zeros(self.lanes, dtype=np.int64)
        # The open task episode and sub-episode; the run's totals.
        self.env_steps, self.timeouts = zeros.copy(), zeros.copy()
        self.sub_episode_steps = zeros.copy()
        self.total_env_steps, self.total_timeouts, self.goals = (zeros.copy() for _ in range(3))

    @property
    def length(self) -> np.ndarray:
        """The open task episodes' lengths: env steps plus `reset_penalty` per timeout."""
        return self.env_steps + self.reset_penalty * self.timeouts

    @property
    def returns(self) -> np.ndarray:
        """The open task episodes' returns: -1 per env step, -reset_penalty per timeout."""
        return -self.length.astype(np.float64)

    @property
    def steps(self) -> np.ndarray:
        """The run's step counter: every env step costs 1, every timeout `reset_penalty`."""
        return self.total_env_steps + self.reset_penalty * self.total_timeouts

    def record(self, goal_reached: Any, lanes: Lanes = slice(None),
               env_steps: Any = 1) -> tuple[Any, Any]:
        """Book `env_steps` env steps (each lane its own, default 1) on `lanes`, the last of
        which had the goal test `goal_reached` and none before it. Returns (terminated,
        truncated) of those lanes: the goal; else a timeout, the sub-episode having reached the
        time limit, which charges `reset_penalty`.

        One lane (an int `lanes`, a bool `goal_reached`) goes through on NumPy scalars, which
        costs a few microseconds: the training loop books every env step here.
        """
        reached = (np.bool_(goal_reached) if isinstance(goal_reached, bool | np.bool_)
                   else np.asarray(goal_reached, dtype=bool))
        sub = self.sub_episode_steps[lanes] + env_steps
        truncated = (sub >= self.time_limit) > reached  # at the limit and not the goal
        self.sub_episode_steps[lanes] = sub
        self.env_steps[lanes] += env_steps
        self.total_env_steps[lanes] += env_steps
        self.timeouts[lanes] += truncated
        self.total_timeouts[lanes] += truncated
        self.goals[lanes] += reached
        return reached, truncated

    def reset(self, lanes: Lanes = slice(None), keep_goal: Any = False) -> None:
        """A reset of `lanes`: a new sub-episode; unless `keep_goal` (per lane or for all), a
        new task episode too."""
        self.sub_episode_steps[lanes] = 0
        if isinstance(keep_goal, bool | np.bool_):
            if not keep_goal:
                self.env_steps[lanes] = 0
                self.timeouts[lanes] = 0
            return
        new = ~np.asarray(keep_goal, dtype=bool)
        for counter in (self.env_steps, self.timeouts):
            counter[lanes] = np.where(new, 0, counter[lanes])

    def summary(self, lane: int = 0) -> dict[str, Any]:
        """The open task episode of one lane: return, length, timeouts, env_steps."""
        return {"return": float(self.returns[lane]), "length": int(self.length[lane]),
                "timeouts": int(self.timeouts[lane]), "env_steps": int(self.env_steps[lane])}
