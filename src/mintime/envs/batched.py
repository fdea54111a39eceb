"""The batched MuJoCo engine: many lanes of one task stepped at once, each lane exactly its env.

Lane i of a batch is the env `mintime.registry` builds with ``seed=seeds[i]``: its resets
draw what that env's resets draw, and its steps follow the same physics, bit for bit.

- `MuJoCoSims` runs simulations of one MuJoCo task on MuJoCo's native thread pool
  (`mujoco.batch.Batch`): load reset states, put goals, `step` (one env step: `mj_step` x the
  env's substeps on its full integration state, then the position and velocity stages, as
  dm_control's step ends with mj_step1) and `rollout` (many env steps with the goal test's
  inputs recorded after each, for the hit diagnostic). Everything task-specific comes from
  the env's public `batch_physics()` (a `mintime.envs.batch_physics.BatchPhysics`): the
  model, the substeps, the fields its observation and goal test read, the observation and
  goal test themselves (the env's own, written over arrays), where the goal lives in the
  model, and each lane's resets.
- `Resets`: each lane's reset states and goals, in the order its env draws them.
- Lane batches with the evaluation's interface: `n`; `reset(lanes, keep_goal) -> obs` of those
  lanes; `step(actions, lanes) -> (obs, goal_reached, goal_distance)` of those lanes.
  `MuJoCoBatch` (the MuJoCo tasks) is `MuJoCoSims` + `Resets`; `EnvList` steps one GoalEnv per
  lane (any task). `keep_goal=True` is the goal-keeping reset (the minimum-time formulation's
  reset after a timeout). After a step, `guiding_rewards` holds the stepped lanes'
  ``info["guiding_reward"]`` where the task reports its own guiding reward (A.3's image reward
  of the robot arm tasks and sim-visual-reacher), else None: what `GuidingReward.reward` takes
  as ``info["guiding_reward"]``.

Stacked seeds: training lanes (`mintime.loops.stacked`) are N ordinary envs for now, since
each seed's checkpoint holds its env's state in the single env's format. A lane here is
already one seeded env with its own reset stream and goal, resetting at its own times, so
N seeds x E episodes are N * E lanes when the training lanes move onto this engine.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from mintime.envs.batch_physics import BatchPhysics, Fields  # noqa: F401 (re-exported)

Step = tuple[Any, np.ndarray, np.ndarray]
#: A batch of observations: an array (lanes, ...), or for pixel tasks a dict of such arrays.
Observations = Any
#: MjData fields of the integration state (what a load sets and mj_step advances). Any other
#: field a goal test reads is derived by MuJoCo's position stage (geom_xpos, xpos, site_xpos).
_STATE_FIELDS = frozenset({"time", "qpos", "qvel", "act", "ctrl", "qacc_warmstart"})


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


# -- the engine ------------------------------------------------------------------------------
class MuJoCoSims:
    """`nsim` simulations of one MuJoCo task on one `mujoco.batch.Batch`.

    `persistent` keeps one MjData per simulation, so that a `step` continues from the stages
    the previous one computed (the evaluation's stepping); `rollout` needs no such thing.
    Each simulation has its own copy of the model field its goal lives in.
    """

    def __init__(self, physics: BatchPhysics, nsim: int, threads: int = 1,
                 persistent: bool = False) -> None:
        from mujoco import batch as mjbatch

        self.physics = physics
        self.batch = mjbatch.Batch(physics.model, nsim=nsim,
                                   nthread=max(1, min(threads, nsim)), persistent=persistent)
        self._bound = {name: self.batch.bind(name) for name in physics.fields}
        self._ctrl = self.batch.bind("ctrl")
        field = physics.goal_model_field
        self._goal = None if field is None else self.batch.expand(field)

    def load(self, sims: Any, states: np.ndarray) -> None:
        """Give simulations their (reset) states."""
        self.batch.state[sims] = states

    def set_goal(self, sims: Any, goal: np.ndarray) -> None:
        """Put one goal into the models of some simulations."""
        if self._goal is not None:
            self._goal[(sims, *self.physics.goal_index)] = goal

    def forward(self, sims: np.ndarray) -> None:
        """The position and velocity stages at the loaded states (what a reset leaves)."""
        import mujoco

        self.batch.forward(ids=sims, stage=mujoco.mjtStage.mjSTAGE_VEL)

    def fields(self, sims: np.ndarray) -> dict[str, np.ndarray]:
        """The fields the env reads, of some simulations at their current states."""
        return {name: value[sims] for name, value in self._bound.items()}

    def step(self, sims: np.ndarray, actions: np.ndarray) -> None:
        """One env step of some simulations: hold each action for the env's substeps."""
        import mujoco

        before = self.batch.warning[sims, :, 1].copy()
        self._ctrl[sims] = actions
        self.batch.step(ids=sims, nstep=self.physics.substeps,
                        stage=mujoco.mjtStage.mjSTAGE_VEL)
        self._check_warnings(sims, before)

    def rollout(self, sims: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Step simulations through their actions, (sims, K, nu): the goal test's fields
        after each of the K env steps, (sims, K, ...)."""
        import mujoco

        n_sub = self.physics.substeps
        if n_sub > 1:
            actions = np.repeat(actions, n_sub, axis=1)  # dm_control holds an action n_sub steps
        names = self.physics.goal_fields
        kinematic = tuple(name for name in names if name not in _STATE_FIELDS)
        state = tuple(name for name in names if name in _STATE_FIELDS)
        bound = {name: self.batch.bind(name) for name in kinematic}
        before = self.batch.warning[sims, :, 1].copy()
        record = self.batch.rollout(actions.shape[1], control=actions, record=names, ids=sims)
        # mj_step leaves the position stage of the state *before* its last substep, but the
        # goal test reads it after the env step (dm_control's step ends with mj_step1). So an
        # env step's kinematics are the next record's; the last step's are computed at the
        # new state.
        self.batch.forward(ids=sims, stage=mujoco.mjtStage.mjSTAGE_POS)
        self._check_warnings(sims, before)
        values = {name: np.concatenate([record[name][:, n_sub::n_sub],
                                        bound[name][sims][:, None]], axis=1)
                  for name in kinematic}
        for name in state:
            values[name] = record[name][:, n_sub - 1::n_sub]
        return values

    def _check_warnings(self, sims: np.ndarray, before: np.ndarray) -> None:
        """dm_control raises PhysicsError when a step raises a MuJoCo warning; so does this."""
        rose = np.nonzero((self.batch.warning[sims, :, 1] > before).any(axis=1))[0]
        if rose.size:
            from dm_control.rl.control import PhysicsError

            raise PhysicsError(f"Physics state is invalid (MuJoCo warning in simulation "
                               f"{sims[rose[0]]})")


class Resets:
    """Each lane's reset states and goals in the order its env draws them, drawn on demand
    and kept (the hit diagnostic replays them for every time limit).

    Reset k of lane i is what the k-th `reset()` of the env built with ``seed=seeds[i]``
    gives. A goal-keeping reset draws the same numbers and leaves the same physics state (the
    goal lives in the model, not in the state), so it is reset k with the goal kept.
    """

    def __init__(self, physics: BatchPhysics, seeds: Sequence[int]) -> None:
        self._streams = [physics.reset_stream(int(s)) for s in seeds]
        self._states: list[list[np.ndarray]] = [[] for _ in seeds]
        self._goals: list[list[np.ndarray]] = [[] for _ in seeds]

    def states(self, lane: int, k: int, count: int = 1) -> np.ndarray:
        """Reset states k, ..., k + count - 1 of `lane`, (count, nstate)."""
        states, goals, stream = self._states[lane], self._goals[lane], self._streams[lane]
        while len(states) < k + count:
            state, goal = stream.draw()
            states.append(state)
            goals.append(goal)
        return np.stack(states[k:k + count])

    def goal(self, lane: int, k: int) -> np.ndarray:
        """The goal reset k of `lane` draws."""
        self.states(lane, k)
        return self._goals[lane][k]


# -- lane batches (the evaluation's interface) ---------------------------------------------------
class EnvList:
    """One GoalEnv per lane."""

    def __init__(self, envs: Sequence[Any]) -> None:
        self.envs = list(envs)
        self.n = len(self.envs)
        #: The last step's lanes' own guiding rewards (None: the task has none).
        self.guiding_rewards: np.ndarray | None = None

    def reset(self, lanes: np.ndarray, keep_goal: bool) -> np.ndarray:
        options = {"keep_goal": True} if keep_goal else None
        return stack([self.envs[i].reset(options=options)[0] for i in lanes])

    def step(self, actions: np.ndarray, lanes: np.ndarray) -> Step:
        obs, reached, distance = [], np.zeros(len(lanes), bool), np.zeros(len(lanes))
        guiding: list[float] = []
        for k, i in enumerate(lanes):
            o, _, _, _, info = self.envs[i].step(actions[k])
            obs.append(o)
            reached[k], distance[k] = info["goal_reached"], info["goal_distance"]
            if info.get("guiding_reward") is not None:
                guiding.append(float(info["guiding_reward"]))
        self.guiding_rewards = np.array(guiding) if len(guiding) == len(lanes) else None
        return stack(obs), reached, distance

    def close(self) -> None:
        for env in self.envs:
            env.close()


class MuJoCoBatch:
    """Every lane of a MuJoCo task on one `MuJoCoSims` (simulation i is lane i).

    `env` (built with the lanes' options) is the lanes' scratch env: it draws their resets,
    each lane from its own seeded task (`Resets`).
    """

    def __init__(self, env: Any, seeds: Sequence[int], threads: int = 1) -> None:
        self.env = env
        self.n = len(seeds)
        physics = env.batch_physics()
        self.sims = MuJoCoSims(physics, self.n, threads, persistent=True)
        self.resets = Resets(physics, seeds)
        self._next = np.zeros(self.n, dtype=np.int64)  # each lane's next reset
        self._goals: list[np.ndarray | None] = [None] * self.n
        #: The MuJoCo tasks have no guiding reward of their own (Table 1's rule applies).
        self.guiding_rewards: np.ndarray | None = None

    def reset(self, lanes: np.ndarray, keep_goal: bool) -> np.ndarray:
        sims = self.sims
        for i in lanes:
            k = int(self._next[i])
            self._next[i] += 1
            sims.load(i, self.resets.states(i, k)[0])
            if not keep_goal or self._goals[i] is None:  # an env's first reset draws a goal
                self._goals[i] = self.resets.goal(i, k)
            sims.set_goal(i, self._goals[i])
        sims.forward(lanes)
        return sims.physics.observe(sims.fields(lanes))

    def step(self, actions: np.ndarray, lanes: np.ndarray) -> Step:
        sims = self.sims
        sims.step(lanes, actions)
        fields = sims.fields(lanes)
        reached, distance = sims.physics.goal_test(fields)
        return sims.physics.observe(fields), reached, distance

    def close(self) -> None:
        self.env.close()
