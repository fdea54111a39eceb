"""Many episodes of one task stepped side by side, for evaluation.

Lane i of a batch is the env `mintime.envs.registry` builds with ``seed=seeds[i]``: its resets
draw what that env's resets draw, and its steps follow the same physics. Two implementations
share one interface:

- `EnvList` steps one GoalEnv per lane (any task).
- `MuJoCoBatch` (reacher, ball-in-cup) steps every lane at once on MuJoCo's native thread pool
  (`mujoco.batch.Batch`) and computes observations and goal tests as array operations. The
  resets are the env's own (dm_control's `initialize_episode` with each lane's task RNG), the
  physics is `mj_step` on the env's full integration state, followed by the position and
  velocity stages as dm_control's step ends (mj_step1), so a lane follows the trajectory of its
  env bit for bit (`tests/test_evaluate.py` checks it against `EnvList`).

Interface: `n`; `reset(lanes, keep_goal) -> obs` of those lanes; `step(actions, lanes) ->
(obs, goal_reached, goal_distance)` of those lanes. `keep_goal=True` is the goal-keeping reset
(the minimum-time formulation's reset after a timeout).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

Step = tuple[Any, np.ndarray, np.ndarray]
#: A batch of observations: an array (lanes, ...), or for pixel tasks a dict of such arrays.
Observations = Any


def stack(observations: Sequence[Any]) -> Observations:
    """One observation per lane as a batch (dicts key by key)."""
    if isinstance(observations[0], dict):
        return {key: np.stack([o[key] for o in observations]) for key in observations[0]}
    return np.stack(observations)


def take(obs: Observations, lanes: np.ndarray) -> Observations:
    """The observations of some lanes."""
    if isinstance(obs, dict):
        return {key: value[lanes] for key, value in obs.items()}
    return obs[lanes]


def put(obs: Observations, lanes: np.ndarray, values: Observations) -> None:
    """Overwrite the observations of some lanes."""
    if isinstance(obs, dict):
        for key, value in obs.items():
            value[lanes] = values[key]
    else:
        obs[lanes] = values


class EnvList:
    """One GoalEnv per lane."""

    def __init__(self, envs: Sequence[Any]) -> None:
        self.envs = list(envs)
        self.n = len(self.envs)

    def reset(self, lanes: np.ndarray, keep_goal: bool) -> np.ndarray:
        options = {"keep_goal": True} if keep_goal else None
        return stack([self.envs[i].reset(options=options)[0] for i in lanes])

    def step(self, actions: np.ndarray, lanes: np.ndarray) -> Step:
        obs, reached, distance = [], np.zeros(len(lanes), bool), np.zeros(len(lanes))
        for k, i in enumerate(lanes):
            o, _, _, _, info = self.envs[i].step(actions[k])
            obs.append(o)
            reached[k], distance[k] = info["goal_reached"], info["goal_distance"]
        return stack(obs), reached, distance

    def close(self) -> None:
        for env in self.envs:
            env.close()


class MuJoCoBatch:
    """Every lane of a dm_control task on one `mujoco.batch.Batch`.

    `env` (a ReacherEnv or BallInCupEnv, built with the lanes' options) draws the resets: each
    lane has its own task (and so its own RNG, seeded as the lane's env seeds it), put into
    `env` for the lane's reset. The goal a lane keeps lives in the model (reacher: the target's
    position), so each simulation has its own copy of that field.
    """

    def __init__(self, env: Any, seeds: Sequence[int], threads: int = 1) -> None:
        import mujoco
        from mujoco import batch as mjbatch

        from mintime.envs.dm_control_tasks import _FULL_STATE

        self.env = env
        self.n = len(seeds)
        self.tasks = [env._make_task(np.random.RandomState(int(s))) for s in seeds]
        env.reset()  # the first reset sets the model up (reacher: the target's size)
        model = env.physics.model.ptr
        self._data = env.physics.data.ptr
        self._spec = _FULL_STATE
        self._state = np.empty(mujoco.mj_stateSize(model, _FULL_STATE))
        self.batch = mjbatch.Batch(model, nsim=self.n, nthread=max(1, min(threads, self.n)),
                                   persistent=True)
        self.view = env.batch_view(self.batch)
        self._ctrl = self.batch.bind("ctrl")
        self._goals: list[np.ndarray] = [env._get_goal()] * self.n
        self._n_sub = env._n_sub_steps

    def reset(self, lanes: np.ndarray, keep_goal: bool) -> np.ndarray:
        import mujoco

        env = self.env
        for i in lanes:
            env.task = self.tasks[i]
            env.reset()  # draws this lane's reset (and a goal, kept or not below)
            mujoco.mj_getState(env.physics.model.ptr, self._data, self._state, self._spec)
            if not keep_goal:
                self._goals[i] = env._get_goal()
            self.batch.state[i] = self._state
            self.view.set_goal(i, self._goals[i])
        self.batch.forward(ids=lanes, stage=mujoco.mjtStage.mjSTAGE_VEL)
        return self.view.observation(lanes)

    def step(self, actions: np.ndarray, lanes: np.ndarray) -> Step:
        import mujoco

        warnings_before = self.batch.warning[lanes, :, 1].copy()
        self._ctrl[lanes] = actions
        self.batch.step(ids=lanes, nstep=self._n_sub, stage=mujoco.mjtStage.mjSTAGE_VEL)
        rose = np.nonzero((self.batch.warning[lanes, :, 1] > warnings_before).any(axis=1))[0]
        if rose.size:
            from dm_control.rl.control import PhysicsError

            raise PhysicsError(f"Physics state is invalid (MuJoCo warning in lane "
                               f"{lanes[rose[0]]})")
        view = self.view
        return view.observation(lanes), view.goal_reached(lanes), view.goal_distance(lanes)

    def close(self) -> None:
        self.env.close()


def make_batch(env_id: str, options: dict[str, Any], seeds: Sequence[int],
               threads: int = 1) -> EnvList | MuJoCoBatch:
    """Lanes of `env_id` built with `options`, lane i seeded with `seeds[i]`."""
    from mintime.envs.registry import get_spec

    spec = get_spec(env_id)
    first = spec.factory(seed=int(seeds[0]), **options)
    if getattr(first, "batch_view", None) is not None:
        return MuJoCoBatch(first, seeds, threads)
    return EnvList([first] + [spec.factory(seed=int(s), **options) for s in seeds[1:]])
