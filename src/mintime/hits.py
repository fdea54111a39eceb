"""The initial-policy target-hit diagnostic: which time limit lets a minimum-time task be learned.

Sec. 5 of the paper ("Does Choice of Time Limit Impact Success in Minimum-Time Tasks?") counts
the *target hits* of the initial policy, the number of times it reaches the goal within 20K
steps, for each choice of time limit; Sec. 6 turns it into a heuristic: an average of 10 target
hits per 20K steps is enough for SAC to learn the task. This module runs that protocol.

Protocol, for one seed and one time limit T, with a budget of `steps` steps:

* The initial policy ignores the observation and draws a fresh action every step:
  ``squashed`` a = tanh(e), e ~ N(0, I) (SAC's initial policy, the default); ``gaussian``
  a = e clipped to the action bounds (the paper's literal "initial Gaussian policy N(0, 1)");
  ``uniform`` a ~ U(low, high).
* A target hit is a step at which the env's goal test holds: the test the minimum-time
  formulation terminates on (reacher: in the target and, by default, the velocity tolerance).
  It ends the task episode; the next sub-episode starts with a full reset (a new goal).
* A sub-episode that reaches T steps without a hit is a timeout: the agent is reset keeping the
  goal, and the reset is charged `reset_penalty` steps of the budget.

Budget rule (the same as `mintime train`'s `--steps`): every env step costs 1 and a timeout
costs `reset_penalty` more; a step is taken while the budget used so far is below `steps`, so
the last step may take the budget up to ``steps + reset_penalty`` (if it times out) and a run
makes at most `steps` env steps.

Seeding (identical for both paths): for seed s, the env is built with ``seed=s`` (so its resets
draw from the task's own RNG seeded with s) and the actions come, in order, from
``np.random.default_rng(SeedSequence(s).spawn(1)[0])``: the first child of s, so the actions are
independent of an env that seeds a PCG64 with s itself (dot-reacher's gymnasium RNG). Every time
limit sees the same action stream and the same sequence of reset states: a paired design
(common random numbers), so the time limits are compared on the same luck.

Two paths give identical counts:

* the generic path steps ``mintime.make(env_id, formulation="min-time", time_limit=T,
  reset_penalty=P, seed=s, **env_kwargs)`` one step at a time (any GoalEnv);
* the fast path (reacher-easy, reacher-hard, ball-in-cup) draws the actions up front and steps
  all seeds of one time limit side by side (for short time limits, several sub-episodes per
  seed) on MuJoCo's native thread pool (`mujoco.batch.Batch`), with the goal test vectorised.
  It is exact, not an approximation: the reset states are the env's own (`env.reset()`, i.e.
  dm_control's `initialize_episode` with the task's RNG), the physics is MuJoCo's `mj_step` on
  the env's full integration state (warm start included), which is what dm_control's legacy
  step computes, and the goal test reads the very MuJoCo quantities the env reads. See
  `docs/hits.md` for why this is bit-identical, and `tests/test_hits.py`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mintime.errors import UserError
from mintime.stats import mean_ci95
from mintime.values import integer, number, parse_integer

POLICIES = ("squashed", "gaussian", "uniform")
#: Sec. 6: "an average of 10 target hits per 20K steps is sufficient for successful learning".
THRESHOLD = 10.0
THRESHOLD_STEPS = 20_000
#: Sec. 5 counts the hits of the initial policy "within 20K timesteps".
DEFAULT_STEPS = 20_000
#: The reset penalty of the paper's simulation code (Sec. 3's example charges 20 as well).
DEFAULT_RESET_PENALTY = 20
DEFAULT_TIME_LIMITS = (1, 2, 5, 10, 25, 50, 100, 500, 1000, 5000)
#: Sec. 5's learning curves average 30 independent runs.
DEFAULT_SEEDS = 30
CSV_COLUMNS = ("env", "time_limit", "seed", "target_hits", "timeouts", "env_steps")

#: Fast path: at most this many env steps per batched rollout call. A lane whose sub-episode
#: ends inside a chunk wastes the rest of it; shorter chunks cost more calls.
CHUNK = 256
#: Fast path: a reacher distance this close (relative) to the target radius is decided by the
#: env's own `goal_reached` instead of the vectorised test (whose sqrt may round differently).
BORDER_RTOL = 1e-9


# -- the initial policy ---------------------------------------------------------------------
class ActionStream:
    """The initial policy's actions for one seed, drawn in order from one Generator.

    ``draw(n)`` returns the next n actions, (n, act_dim) float64; one ``draw(n)`` gives the same
    numbers as n calls of ``draw(1)`` (NumPy's Generator fills arrays in order), so the fast path
    can draw a whole budget at once while the generic path draws step by step.
    """

    def __init__(self, policy: str, seed: int, low: np.ndarray, high: np.ndarray) -> None:
        if policy not in POLICIES:
            raise UserError(f"unknown policy {policy!r}; valid policies: {', '.join(POLICIES)}")
        self.policy = policy
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        if not (np.all(np.isfinite(self.low)) and np.all(np.isfinite(self.high))):
            raise UserError("the initial-policy diagnostic needs finite action bounds")
        self._unit = bool(np.all(self.low == -1.0) and np.all(self.high == 1.0))
        self.rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])

    def draw(self, n: int) -> np.ndarray:
        shape = (n, self.low.size)
        if self.policy == "uniform":
            return self.rng.uniform(self.low, self.high, size=shape)
        e = self.rng.standard_normal(shape)
        if self.policy == "gaussian":
            return np.clip(e, self.low, self.high)
        a = np.tanh(e)  # SAC's squashed Gaussian at initialisation (mean 0, std 1)
        if self._unit:
            return a
        return self.low + (a + 1.0) * 0.5 * (self.high - self.low)


# -- results ----------------------------------------------------------------------------------
@dataclass
class HitsResult:
    """Counts per (time limit, seed): arrays of shape (len(time_limits), len(seeds))."""

    env: str
    time_limits: tuple[int, ...]
    seeds: tuple[int, ...]
    steps: int
    reset_penalty: int
    policy: str
    env_kwargs: dict[str, Any]
    target_hits: np.ndarray
    timeouts: np.ndarray
    env_steps: np.ndarray
    fast: bool = False
    wall_time: float = 0.0

    def mean(self) -> np.ndarray:
        """Mean target hits per time limit (over seeds)."""
        return self.target_hits.mean(axis=1)

    def ci95(self) -> tuple[np.ndarray, np.ndarray]:
        """95% confidence interval of the mean per time limit (Student's t over seeds).

        The lower end is clipped at 0 (hits are counts); NaN with one seed.
        """
        _, low, high = mean_ci95(self.target_hits, axis=1)
        return np.maximum(low, 0.0), high

    def summary(self) -> list[dict[str, Any]]:
        """One row per time limit: mean, 95% CI, min and max target hits."""
        low, high = self.ci95()
        return [
            {"time_limit": t, "mean_hits": float(m), "ci_low": float(lo), "ci_high": float(hi),
             "min": int(row.min()), "max": int(row.max())}
            for t, m, lo, hi, row in zip(self.time_limits, self.mean(), low, high,
                                         self.target_hits, strict=True)
        ]

    def rows(self) -> list[dict[str, Any]]:
        """The rows of hits.csv, one per (time limit, seed), in `CSV_COLUMNS`."""
        return [
            {"env": self.env, "time_limit": t, "seed": s,
             "target_hits": int(self.target_hits[i, j]), "timeouts": int(self.timeouts[i, j]),
             "env_steps": int(self.env_steps[i, j])}
            for i, t in enumerate(self.time_limits)
            for j, s in enumerate(self.seeds)
        ]


# -- counting -------------------------------------------------------------------------------
def count_hits(
    env_id: str,
    time_limits: Sequence[int],
    seeds: Sequence[int] | int,
    steps: int = DEFAULT_STEPS,
    reset_penalty: int = DEFAULT_RESET_PENALTY,
    policy: str = "squashed",
    env_kwargs: dict[str, Any] | None = None,
    fast: bool | None = None,
    threads: int | None = None,
) -> HitsResult:
    """Count the initial policy's target hits for each time limit and seed (Sec. 5).

    Args:
        env_id: a registered env (`mintime.ENVS`).
        time_limits: the time limits to try (positive; sorted, duplicates dropped).
        seeds: the seeds, or how many (0, 1, ..., seeds - 1).
        steps: the budget per run, in env steps plus reset penalties (Sec. 5: 20K).
        reset_penalty: steps of budget charged per timeout (0: env steps only).
        policy: "squashed" (SAC's initial policy), "gaussian" or "uniform".
        env_kwargs: env options, as `mintime.make` takes them (velocity_tolerance=None ...).
        fast: True for the batched MuJoCo path (an error where there is none), False for the
            generic path, None for the fast path where the env has one.
        threads: MuJoCo threads of the fast path (default: the CPUs, at most 8). The counts do
            not depend on it.

    Raises ValueError (a `UserError`) for bad input.
    """
    import mintime

    time_limits, seed_list = _check_grid(time_limits, seeds, steps, reset_penalty, policy)
    threads = _threads(threads)
    env_kwargs = dict(env_kwargs or {})
    start = time.perf_counter()
    env = mintime.make(env_id, formulation="min-time", time_limit=time_limits[0],
                       reset_penalty=reset_penalty, **env_kwargs).unwrapped  # checks options
    task_cls = _fast_task_for(env)
    if fast and task_cls is None:
        raise UserError(f"{env_id} has no fast path (only the MuJoCo tasks have one)")
    use_fast = task_cls is not None if fast is None else bool(fast)
    if use_fast:
        counts = _count_fast(env, task_cls, time_limits, seed_list, steps, reset_penalty,
                             policy, threads)
    else:
        counts = _count_generic(env_id, time_limits, seed_list, steps, reset_penalty, policy,
                                env_kwargs)
    env.close()
    return HitsResult(env_id, time_limits, seed_list, steps, reset_penalty, policy, env_kwargs,
                      *counts, fast=use_fast, wall_time=time.perf_counter() - start)


def _check_grid(
    time_limits: Sequence[int], seeds: Sequence[int] | int, steps: int, reset_penalty: int,
    policy: str,
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    if policy not in POLICIES:
        raise UserError(f"unknown policy {policy!r}; valid policies: {', '.join(POLICIES)}")
    limits = [integer("time limit", t, 1) for t in time_limits]
    if not limits:
        raise UserError("time limits: none given")
    if isinstance(seeds, int | np.integer) and not isinstance(seeds, bool):
        if seeds < 1:
            raise UserError(f"seeds must be at least 1, got {seeds}")
        seed_list = tuple(range(int(seeds)))
    else:
        seed_list = tuple(integer("seed", s) for s in seeds)
        if not seed_list or len(set(seed_list)) != len(seed_list) or min(seed_list) < 0:
            raise UserError(f"seeds must be distinct non-negative integers, got {seeds!r}")
    integer("steps", steps, 1)
    integer("reset penalty", reset_penalty, 0)
    return tuple(sorted(set(limits))), seed_list


def _threads(threads: int | None) -> int:
    if threads is None:
        return min(os.cpu_count() or 1, 8)
    return integer("threads", threads, 1)


def _count_generic(
    env_id: str, time_limits: tuple[int, ...], seeds: tuple[int, ...], steps: int,
    reset_penalty: int, policy: str, env_kwargs: dict[str, Any],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step the min-time formulation of the env one step at a time (any GoalEnv)."""
    shape = (len(time_limits), len(seeds))
    hits, timeouts, env_steps = (np.zeros(shape, dtype=np.int64) for _ in range(3))
    for i, time_limit in enumerate(time_limits):
        for j, seed in enumerate(seeds):
            hits[i, j], timeouts[i, j], env_steps[i, j] = count_one(
                env_id, time_limit, seed, steps, reset_penalty, policy, env_kwargs)
    return hits, timeouts, env_steps


def count_one(
    env_id: str, time_limit: int, seed: int, steps: int = DEFAULT_STEPS,
    reset_penalty: int = DEFAULT_RESET_PENALTY, policy: str = "squashed",
    env_kwargs: dict[str, Any] | None = None,
) -> tuple[int, int, int]:
    """(target_hits, timeouts, env_steps) of one run through the Gymnasium env: the reference."""
    import mintime

    env = mintime.make(env_id, formulation="min-time", time_limit=time_limit,
                       reset_penalty=reset_penalty, seed=seed, **(env_kwargs or {}))
    space = env.action_space
    actions = ActionStream(policy, seed, space.low, space.high)
    env.reset()
    used = hits = timeouts = env_steps = 0
    while used < steps:
        _, _, terminated, truncated, _ = env.step(actions.draw(1)[0])
        env_steps += 1
        used += 1
        if terminated:  # the goal: the next reset draws a new goal
            hits += 1
            env.reset()
        elif truncated:  # the time limit: the next reset keeps the goal, at a cost
            timeouts += 1
            used += reset_penalty
            env.reset()
    env.close()
    return hits, timeouts, env_steps


# -- the fast path -----------------------------------------------------------------------------
class _FastTask:
    """How the fast path reads one MuJoCo task's goal test from batched MuJoCo data.

    `kinematic` fields are computed by MuJoCo's position stage (`mj_kinematics`); `state`
    fields are integrated by `mj_step`. The vectorised test returns (hit, borderline): where
    borderline is set, the env's own `goal_reached` decides from the same MuJoCo numbers.
    """

    kinematic: tuple[str, ...] = ()
    state: tuple[str, ...] = ()

    def __init__(self, env: Any) -> None:
        self.env = env

    def prepare(self, batch: Any) -> None:
        """Give the batch whatever per-simulation model fields the goals need."""

    def set_goal(self, batch: Any, sims: np.ndarray, goal: np.ndarray) -> None:
        """Put one goal into the models of some simulations."""

    def goal_test(self, values: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError


class _ReacherTask(_FastTask):
    """Fingertip within target radius + finger radius of the target centre (dm_control's test);
    with a velocity tolerance also |qvel| <= tolerance per joint. The target is a model field
    (geom_pos), so each simulation gets its own copy of it."""

    kinematic = ("geom_xpos",)
    state = ("qvel",)

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        self.target, self.finger = env._target, env._finger
        self.radii = env._geom_size[self.target, 0] + env._geom_size[self.finger, 0]
        self.tolerance = env.velocity_tolerance

    def prepare(self, batch: Any) -> None:
        self._geom_pos = batch.expand("geom_pos")

    def set_goal(self, batch: Any, sims: np.ndarray, goal: np.ndarray) -> None:
        self._geom_pos[sims, self.target, :2] = goal

    def goal_test(self, values: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        xpos = values["geom_xpos"]
        d = xpos[..., self.target, :2] - xpos[..., self.finger, :2]
        dist = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])
        hit = dist <= self.radii
        border = np.abs(dist - self.radii) <= BORDER_RTOL * self.radii
        if self.tolerance is not None:
            slow = np.all(np.abs(values["qvel"]) <= self.tolerance, axis=-1)
            hit &= slow
            border &= slow
        return hit, border


class _BallInCupTask(_FastTask):
    """Ball inside the cup: |ball - target site| < target half-size - ball radius in x and z.
    Subtraction, abs and comparison are exact elementwise, so nothing is borderline."""

    kinematic = ("xpos", "site_xpos")

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        self.target, self.ball = env._target, env._ball
        self.inner_half_size = env._inner_half_size

    def goal_test(self, values: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        offset = (values["site_xpos"][..., self.target, :][..., [0, 2]]
                  - values["xpos"][..., self.ball, :][..., [0, 2]])
        hit = np.all(np.abs(offset) < self.inner_half_size, axis=-1)
        return hit, np.zeros_like(hit)


def _fast_task_for(env: Any) -> type[_FastTask] | None:
    from mintime.envs.dm_control_tasks import BallInCupEnv, ReacherEnv

    # Exact types: a subclass may change the goal test or the stepping.
    return {ReacherEnv: _ReacherTask, BallInCupEnv: _BallInCupTask}.get(type(env))


class _Resets:
    """Each seed's reset states in the order its env draws them, shared by all time limits.

    Reset k of seed s is what the k-th `reset()` of the env built with ``seed=s`` gives:
    dm_control's `initialize_episode` with the task's RNG seeded with s, inside
    `physics.reset_context()`. One env serves every seed: ``env.reset(seed=s)`` is that env's
    first reset (a new task RNG seeded with s), and between blocks of resets each seed's RNG
    state is saved and put back into the task's RNG. The state kept is the env's checkpoint
    state (MuJoCo's integration state: time, qpos, qvel, act, warm start, controls, applied
    forces). A goal-keeping reset draws the same numbers and leaves the same physics state
    (the goal lives in the model, not in the state), so it is reset k with the goal kept.
    """

    BLOCK = 64  # resets drawn per seed at a time

    def __init__(self, env: Any, seeds: Sequence[int]) -> None:
        import mujoco

        from mintime.envs.dm_control_tasks import _FULL_STATE

        self.env, self.seeds = env, list(seeds)
        self._model, self._data = env.physics.model.ptr, env.physics.data.ptr
        self._spec = _FULL_STATE
        self._size = mujoco.mj_stateSize(self._model, _FULL_STATE)
        self._rng_states: list[Any] = [None] * len(self.seeds)
        self._states: list[list[np.ndarray]] = [[] for _ in self.seeds]
        self._goals: list[list[np.ndarray]] = [[] for _ in self.seeds]

    def states(self, lane: int, k: int, count: int = 1) -> np.ndarray:
        """Reset states k, ..., k + count - 1 of the seed of `lane`, (count, nstate)."""
        missing = k + count - len(self._states[lane])
        if missing > 0:
            self._draw(lane, max(missing, self.BLOCK))
        return np.stack(self._states[lane][k:k + count])

    def goal(self, lane: int, k: int) -> np.ndarray:
        """The goal reset k of the seed of `lane` draws."""
        self.states(lane, k)
        return self._goals[lane][k]

    def _draw(self, lane: int, count: int) -> None:
        import mujoco

        env = self.env
        for i in range(count):
            if i == 0 and self._rng_states[lane] is None:
                env.reset(seed=self.seeds[lane])
            else:
                if i == 0:
                    env.task.random.set_state(self._rng_states[lane])
                env.reset()
            state = np.empty(self._size)
            mujoco.mj_getState(self._model, self._data, state, self._spec)
            self._states[lane].append(state)
            self._goals[lane].append(env._get_goal())
        self._rng_states[lane] = env.task.random.get_state()


def _count_fast(
    env: Any, task_cls: type[_FastTask], time_limits: tuple[int, ...], seeds: tuple[int, ...],
    steps: int, reset_penalty: int, policy: str, threads: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every seed of one time limit at a time on `mujoco.batch.Batch`; see `_run_time_limit`.

    `env` (unwrapped, built as the generic path builds it but for the seed) draws every seed's
    reset states and decides the borderline goal tests.
    """
    resets = _Resets(env, seeds)
    resets.states(0, 0)  # the first reset sets up the model (reacher's target size)
    task = task_cls(env)
    space = env.action_space
    # Every seed's whole action stream, padded so that any round can be sliced from it.
    actions = np.stack([ActionStream(policy, s, space.low, space.high).draw(steps)
                        for s in seeds])
    actions = np.concatenate([actions, np.zeros((len(seeds), CHUNK, actions.shape[2]))], axis=1)
    shape = (len(time_limits), len(seeds))
    hits, timeouts, env_steps = (np.zeros(shape, dtype=np.int64) for _ in range(3))
    for i, time_limit in enumerate(time_limits):
        lanes = _run_time_limit(resets, task, actions, time_limit, steps, reset_penalty,
                                threads)
        hits[i], timeouts[i], env_steps[i] = lanes.hits, lanes.timeouts, lanes.env_steps
    return hits, timeouts, env_steps


class _Lanes:
    """Counters and sub-episode state of the runs (one per seed, a lane) of one time limit."""

    def __init__(self, n: int) -> None:
        zeros = np.zeros(n, dtype=np.int64)
        self.hits, self.timeouts, self.env_steps = zeros.copy(), zeros.copy(), zeros.copy()
        self.used = zeros.copy()  # budget used: env steps + reset penalties
        self.since_reset = zeros.copy()  # env steps in the current sub-episode
        self.next_reset = zeros.copy()  # index of the lane's next reset state
        self.new_goal = np.ones(n, dtype=bool)  # the next reset draws a new goal
        self.goals: list[np.ndarray | None] = [None] * n


def _run_time_limit(
    resets: _Resets, task: _FastTask, actions: np.ndarray, time_limit: int, steps: int,
    reset_penalty: int, threads: int,
) -> _Lanes:
    """Step every seed (a lane) under one time limit until its budget is used.

    Each round simulates up to `CHUNK` env steps per lane, as `segments` of K steps, each a
    simulation of the batch; then the segments are booked in order (`_advance`).

    * A time limit longer than `CHUNK`: one segment per lane, a chunk of its sub-episode
      (K splits the time limit evenly). A lane with no event in its chunk goes on from its
      exact state next round: the batch keeps each simulation's integration state, warm start
      included.
    * A shorter time limit: CHUNK // T whole sub-episodes per lane, side by side, betting that
      the earlier ones time out: segment i starts from reset state k + i (k: the lane's next;
      a goal-keeping reset, so with the same goal) and steps the actions that follow i
      timeouts. The bet holds until the lane's first hit; the segments after it are discarded.

    A segment's first event ends the lane's round: a hit (full reset next), the time limit
    (a goal-keeping reset, `reset_penalty` charged, and the next segment, if any, goes on) or
    the end of the budget. Steps after the event are discarded; the reset states are the env's
    own, whatever the goal (it is a model field), so a discarded one is used again later.
    """
    from mujoco import batch as mjbatch

    n = actions.shape[0]
    if time_limit <= CHUNK:
        k_steps, per_lane = time_limit, CHUNK // time_limit
    else:
        k_steps, per_lane = math.ceil(time_limit / math.ceil(time_limit / CHUNK)), 1
    batch = mjbatch.Batch(resets.env.physics.model.ptr, nsim=n * per_lane,
                          nthread=min(threads, n * per_lane))
    task.prepare(batch)
    lanes = _Lanes(n)
    live = np.arange(n)
    while live.size:
        segments = _segments(lanes, live, per_lane, time_limit, steps, reset_penalty)
        sims = _reset(lanes, live, segments, per_lane, resets, task, batch)
        # Segment i of a lane steps the actions after i whole sub-episodes of K steps.
        offsets = np.concatenate([np.arange(m) * k_steps for m in segments])
        cursor = np.repeat(lanes.env_steps[live], segments) + offsets
        chunk = actions[np.repeat(live, segments)[:, None], cursor[:, None] + np.arange(k_steps)]
        hit = _goal_test(task, _rollout(batch, task, sims, chunk, resets.env._n_sub_steps))
        first_row = np.cumsum(segments) - segments  # row of each lane's segment 0
        going = np.arange(live.size)
        for i in range(per_lane):
            going = going[segments[going] > i]
            if not going.size:
                break
            timed_out = _advance(lanes, live[going], hit[first_row[going] + i], time_limit,
                                 steps, reset_penalty)
            going = going[timed_out & (lanes.used[live[going]] < steps)]
        live = live[lanes.used[live] < steps]
    return lanes


def _segments(lanes: _Lanes, live: np.ndarray, per_lane: int, time_limit: int, steps: int,
              reset_penalty: int) -> np.ndarray:
    """Segments per live lane this round: at most `per_lane`, and no more than

    * its budget can start (sub-episode i starts only if i timeouts, of T + P each, leave
      budget), and
    * about half the sub-episodes it is expected to go without a hit (from its own hit rate so
      far, (hits + 1) / (sub-episodes + 2)): the segments after a hit are wasted.
    """
    if per_lane == 1:
        return np.ones(live.size, dtype=np.int64)
    left = steps - lanes.used[live]
    hit_rate = (lanes.hits[live] + 1) / (lanes.hits[live] + lanes.timeouts[live] + 2)
    bet = np.ceil(0.5 / hit_rate).astype(np.int64)
    return np.minimum(np.minimum(per_lane, bet), -(-left // (time_limit + reset_penalty)))


def _reset(lanes: _Lanes, live: np.ndarray, segments: np.ndarray, per_lane: int,
           resets: _Resets, task: _FastTask, batch: Any) -> np.ndarray:
    """Load the reset states of the lanes that start sub-episodes; the simulations to step.

    Simulation ``lane * per_lane + i`` holds segment i of a lane. A lane in the middle of a
    sub-episode (since_reset > 0, only with one segment) keeps its state.
    """
    sims = []
    for lane, count in zip(live, segments, strict=True):
        first = lane * per_lane
        ids = np.arange(first, first + count)
        sims.append(ids)
        if lanes.since_reset[lane] > 0:
            continue
        k = int(lanes.next_reset[lane])
        batch.state[ids] = resets.states(lane, k, int(count))
        if lanes.new_goal[lane]:
            lanes.goals[lane] = resets.goal(lane, k)
        task.set_goal(batch, ids, lanes.goals[lane])
    return np.concatenate(sims)


def _rollout(
    batch: Any, task: _FastTask, sims: np.ndarray, actions: np.ndarray, n_sub: int,
) -> dict[str, np.ndarray]:
    """Step the simulations through their actions, (sims, K, nu); the goal test's inputs
    after each env step, (sims, K, ...)."""
    import mujoco

    if n_sub > 1:
        actions = np.repeat(actions, n_sub, axis=1)  # dm_control holds an action n_sub steps
    bound = {name: batch.bind(name) for name in task.kinematic}
    warnings_before = batch.warning[sims, :, 1].copy()
    record = batch.rollout(actions.shape[1], control=actions,
                           record=task.kinematic + task.state, ids=sims)
    # mj_step leaves the position stage of the state *before* its last substep, but the goal
    # test reads it after the env step (dm_control's step ends with mj_step1). So an env step's
    # kinematics are the next record's; the last step's are computed at the new state.
    batch.forward(ids=sims, stage=mujoco.mjtStage.mjSTAGE_POS)
    _check_warnings(batch, sims, warnings_before)
    values = {name: np.concatenate([record[name][:, n_sub::n_sub], bound[name][sims][:, None]],
                                   axis=1)
              for name in task.kinematic}
    for name in task.state:
        values[name] = record[name][:, n_sub - 1::n_sub]
    return values


def _goal_test(task: _FastTask, values: dict[str, np.ndarray]) -> np.ndarray:
    """The vectorised goal test, with borderline cases decided by the env's own test."""
    hit, border = task.goal_test(values)
    data = task.env.physics.data.ptr
    for row, col in zip(*np.nonzero(border), strict=True):
        for name, value in values.items():
            getattr(data, name)[...] = value[row, col]
        hit[row, col] = task.env.goal_reached()
    return hit


def _advance(
    lanes: _Lanes, ids: np.ndarray, hit: np.ndarray, time_limit: int, steps: int,
    reset_penalty: int,
) -> np.ndarray:
    """Book one segment per lane: the steps up to its first event, and the event.

    The window is what the lane may step in the segment: up to the time limit and up to the
    end of its budget (steps are taken while the budget used is below `steps`, and no step
    before the time limit's costs more than 1). A hit at the time limit's step is a hit.
    Returns which lanes timed out.
    """
    k_steps = hit.shape[1]
    lanes.next_reset[ids] += lanes.since_reset[ids] == 0  # this segment used a reset state
    to_timeout = time_limit - lanes.since_reset[ids]
    window = np.minimum(np.minimum(k_steps, to_timeout), steps - lanes.used[ids])
    in_window = hit & (np.arange(k_steps) < window[:, None])
    got_hit = in_window.any(axis=1)
    taken = np.where(got_hit, in_window.argmax(axis=1) + 1, window)
    timed_out = ~got_hit & (window == to_timeout)
    lanes.env_steps[ids] += taken
    lanes.used[ids] += taken + reset_penalty * timed_out
    lanes.hits[ids] += got_hit
    lanes.timeouts[ids] += timed_out
    lanes.since_reset[ids] = np.where(got_hit | timed_out, 0, lanes.since_reset[ids] + taken)
    lanes.new_goal[ids] = np.where(got_hit | timed_out, got_hit, lanes.new_goal[ids])
    return timed_out


def _check_warnings(batch: Any, sims: np.ndarray, before: np.ndarray) -> None:
    """dm_control raises PhysicsError when a step raises a MuJoCo warning; so does this."""
    rose = np.nonzero((batch.warning[sims, :, 1] > before).any(axis=1))[0]
    if rose.size:
        from dm_control.rl.control import PhysicsError

        raise PhysicsError(f"Physics state is invalid (MuJoCo warning in simulation "
                           f"{sims[rose[0]]})")


# -- the recommendation -----------------------------------------------------------------------
@dataclass
class Recommendation:
    """The time limit with the most mean target hits, and whether it meets Sec. 6's bar."""

    time_limit: int
    mean_hits: float
    threshold: float  # scaled to the result's budget: `threshold` per 20K steps
    meets_threshold: bool
    message: str


def recommend(result: HitsResult, threshold: float = THRESHOLD) -> Recommendation:
    """The time limit with the most mean hits (the smallest on a tie), against the threshold.

    `threshold` is in target hits per 20K steps (Sec. 6: 10) and scales with `result.steps`.
    """
    if not (isinstance(threshold, int | float) and math.isfinite(threshold) and threshold > 0):
        raise UserError(f"threshold must be a positive number, got {threshold!r}")
    means = result.mean()
    best = int(np.argmax(means))
    time_limit, mean_hits = result.time_limits[best], float(means[best])
    scaled = threshold * result.steps / THRESHOLD_STEPS
    meets = mean_hits >= scaled
    budget = f"{result.steps:,} steps"
    bar = f"{_num(scaled)} per {budget} ({_num(threshold)} per 20K, Sec. 6)"
    if meets:
        message = (f"time limit {time_limit}: {mean_hits:.1f} mean target hits per {budget}, "
                   f"meets the threshold of {bar}; train with --time-limit {time_limit}")
    else:
        if mean_hits == 0:
            found = "the initial policy never reached the goal"
        else:
            found = f"the most is {mean_hits:.1f} at time limit {time_limit}"
        hints = ["a larger goal region (e.g. --env-kwargs for a larger target or "
                 "velocity tolerance)", "a curriculum"]
        if len(result.time_limits) > 1 and best == len(result.time_limits) - 1:
            hints.append("time limits above the largest tried")
        elif len(result.time_limits) > 1 and best == 0:
            hints.append("time limits below the smallest tried")
        else:
            hints.append("another range of time limits")
        message = (f"no time limit reaches the threshold of {bar}: {found}; minimum-time "
                   f"learning is unlikely to succeed as is. What helps: "
                   f"{', '.join(hints[:-1])} or {hints[-1]}")
    return Recommendation(time_limit, mean_hits, scaled, bool(meets), message)


def _num(x: float) -> str:
    return f"{x:.3g}" if x != int(x) else str(int(x))


# -- outputs ----------------------------------------------------------------------------------
def write_outputs(result: HitsResult, recommendation: Recommendation, out_dir: Path) -> None:
    """hits.csv (one row per time limit and seed), hits.png and hits.json, each atomic."""
    from mintime.rundir import atomic_write_bytes, atomic_write_text

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    lines = [",".join(CSV_COLUMNS)]
    lines += [",".join(str(row[c]) for c in CSV_COLUMNS) for row in result.rows()]
    atomic_write_text(out_dir / "hits.csv", "\n".join(lines) + "\n")
    atomic_write_bytes(out_dir / "hits.png", _figure(result, recommendation))
    info = {
        "env": result.env, "time_limits": list(result.time_limits), "seeds": list(result.seeds),
        "steps": result.steps, "reset_penalty": result.reset_penalty, "policy": result.policy,
        "env_kwargs": _jsonable(result.env_kwargs), "fast_path": result.fast,
        "wall_time": result.wall_time,
        "recommendation": {
            "time_limit": recommendation.time_limit, "mean_hits": recommendation.mean_hits,
            "threshold": recommendation.threshold,
            "threshold_per_20k": recommendation.threshold * THRESHOLD_STEPS / result.steps,
            "meets_threshold": recommendation.meets_threshold,
            "message": recommendation.message,
        },
        "summary": [{k: (None if isinstance(v, float) and math.isnan(v) else v)
                     for k, v in row.items()} for row in result.summary()],
    }
    atomic_write_text(out_dir / "hits.json", json.dumps(info, indent=2) + "\n")


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _figure(result: HitsResult, recommendation: Recommendation) -> bytes:
    """Mean target hits per time limit with 95% CIs, log x (the paper's Sec. 5 figure)."""
    import io

    from mintime.plots import _pyplot

    plt = _pyplot()
    means = result.mean()
    low, high = result.ci95()
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    x = np.array(result.time_limits, dtype=float)
    if len(result.seeds) > 1:
        yerr = np.vstack([means - low, high - means])
        ax.errorbar(x, means, yerr=yerr, fmt="o-", capsize=4, label="mean, 95% CI")
    else:
        ax.plot(x, means, "o-", label="target hits")
    ax.axhline(recommendation.threshold, color="tab:red", ls="--",
               label=f"threshold ({_num(recommendation.threshold)})")
    best = "recommended" if recommendation.meets_threshold else "most hits (below threshold)"
    ax.plot([recommendation.time_limit], [recommendation.mean_hits], "*", ms=14,
            color="tab:green" if recommendation.meets_threshold else "tab:gray",
            label=f"{best}: {recommendation.time_limit}")
    ax.set_xscale("log")
    ax.set_xticks(x, [str(t) for t in result.time_limits])
    ax.minorticks_off()
    ax.set_xlabel("time limit (steps)")
    ax.set_ylabel(f"target hits per {result.steps:,} steps")
    ax.set_title(f"{result.env}: initial policy ({result.policy}), {len(result.seeds)} seeds, "
                 f"reset penalty {result.reset_penalty}")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="best")
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()


# -- the `mintime hits` command -----------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of `mintime hits`. Values are checked by `command` (one-line errors, status 2)."""
    parser.add_argument("--env", help="the task (see `mintime envs`), e.g. reacher-hard")
    parser.add_argument("--time-limits", default=",".join(map(str, DEFAULT_TIME_LIMITS)),
                        metavar="T1,T2,...", help="time limits to try (default: %(default)s)")
    parser.add_argument("--seeds", default=str(DEFAULT_SEEDS), metavar="N",
                        help="seeds 0..N-1 per time limit (default: %(default)s)")
    parser.add_argument("--steps", default=str(DEFAULT_STEPS), metavar="S",
                        help="budget per run, env steps + reset penalties (default: %(default)s)")
    parser.add_argument("--reset-penalty", default=str(DEFAULT_RESET_PENALTY), metavar="P",
                        help="budget steps charged per timeout (default: %(default)s)")
    parser.add_argument("--policy", default="squashed", metavar="POLICY",
                        help="initial policy: squashed (tanh(N(0,I)), SAC's), gaussian "
                        "(N(0,I) clipped) or uniform (default: %(default)s)")
    parser.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY:VALUE",
                        help="env options, e.g. velocity_tolerance:None")
    parser.add_argument("--threshold", default=str(THRESHOLD), metavar="HITS",
                        help="target hits per 20K steps that suffice (Sec. 6; default: "
                        "%(default)s), scaled with --steps")
    parser.add_argument("--out", metavar="DIR", help="where to write (default: runs/hits-ENV)")
    parser.add_argument("--plain", action="store_true",
                        help="step the Gymnasium env one step at a time (slow; the reference)")
    parser.add_argument("--threads", default=None, metavar="N",
                        help="MuJoCo threads of the fast path (default: the CPUs, at most 8)")


def command(args: argparse.Namespace) -> int:
    """`mintime hits`: count, print the table and the recommendation, write the outputs."""
    from mintime.config import parse_env_kwargs
    from mintime.envs.registry import get_spec

    if not args.env:
        raise UserError("--env is required (see `mintime envs`)")
    get_spec(args.env)
    time_limits = [parse_integer("--time-limits", t, 1) for t in args.time_limits.split(",")]
    seeds = parse_integer("--seeds", args.seeds, 1)
    steps = parse_integer("--steps", args.steps, 1)
    reset_penalty = parse_integer("--reset-penalty", args.reset_penalty)
    threshold = number("--threshold", args.threshold)
    threads = None if args.threads is None else parse_integer("--threads", args.threads, 1)
    if args.policy not in POLICIES:
        raise UserError(f"unknown --policy {args.policy!r}; valid: {', '.join(POLICIES)}")
    env_kwargs = parse_env_kwargs(args.env_kwargs)
    out = Path(args.out or f"runs/hits-{args.env}")
    _check_writable(out)
    result = count_hits(args.env, time_limits, seeds, steps=steps, reset_penalty=reset_penalty,
                        policy=args.policy, env_kwargs=env_kwargs,
                        fast=False if args.plain else None, threads=threads)
    recommendation = recommend(result, threshold)
    print(format_table(result))
    print(f"recommendation: {recommendation.message}")
    write_outputs(result, recommendation, out)
    print(f"wrote {out}/hits.csv, hits.png, hits.json")
    return 0


def format_table(result: HitsResult) -> str:
    """The printed table: time limit, mean hits, 95% CI, min, max."""
    path = "fast path" if result.fast else "generic path"
    lines = [f"target hits of the initial policy ({result.policy}) on {result.env}: "
             f"{len(result.seeds)} seeds x {result.steps:,} steps, reset penalty "
             f"{result.reset_penalty} ({path}, {result.wall_time:.1f} s)",
             f"{'time limit':>10}  {'mean hits':>9}  {'95% CI':>15}  {'min':>5}  {'max':>5}"]
    for row in result.summary():
        ci = ("-" if math.isnan(row["ci_low"])
              else f"[{row['ci_low']:.1f}, {row['ci_high']:.1f}]")
        lines.append(f"{row['time_limit']:>10}  {row['mean_hits']:>9.2f}  {ci:>15}  "
                     f"{row['min']:>5}  {row['max']:>5}")
    return "\n".join(lines)


def _check_writable(out: Path) -> None:
    """Refuse an --out that cannot be written before spending any time counting."""
    from mintime.rundir import check_writable

    check_writable(out, out)

