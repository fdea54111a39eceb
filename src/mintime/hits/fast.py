"""The hit diagnostic's fast path: every seed of one time limit side by side on the batched
MuJoCo engine (`mintime.envs.batched`), with counts identical to the generic path's.

It is exact, not an approximation: the reset states are each seed's env's own (`Resets`:
dm_control's `initialize_episode` with the task's RNG), the physics is MuJoCo's `mj_step` on
the env's full integration state (warm start included), which is what dm_control's step
computes, the goal test is the env's own `goal_test`, over the recorded MuJoCo fields, and the
budget is booked by the minimum-time accounting (`mintime.accounting`) the formulation uses.
See `docs/hits.md` for why this is bit-identical, and `tests/test_hits.py`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mintime.accounting import MinimumTimeAccount
from mintime.envs.batch_physics import BatchPhysics
from mintime.envs.batched import MuJoCoSims, Resets

#: At most this many env steps per batched rollout call. A lane whose sub-episode ends inside
#: a chunk wastes the rest of it; shorter chunks cost more calls.
CHUNK = 256


def has_fast_path(env: Any) -> bool:
    """Whether the engine can step `env` (an unwrapped GoalEnv): it gives `batch_physics()`."""
    return callable(getattr(env, "batch_physics", None))


def count_fast(
    env: Any, time_limits: tuple[int, ...], seeds: tuple[int, ...], actions: np.ndarray,
    steps: int, reset_penalty: int, threads: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(target_hits, timeouts, env_steps), each (time limits, seeds), of every seed's action
    stream `actions` (seeds, steps, nu); one time limit at a time (`_run_time_limit`).

    `env` (unwrapped, built as the generic path builds it) draws every seed's reset states,
    which all time limits share.
    """
    physics = env.batch_physics()
    resets = Resets(physics, seeds)
    # Padded so that any round can be sliced from the streams.
    actions = np.concatenate([actions, np.zeros((len(seeds), CHUNK, actions.shape[2]))], axis=1)
    shape = (len(time_limits), len(seeds))
    hits, timeouts, env_steps = (np.zeros(shape, dtype=np.int64) for _ in range(3))
    for i, time_limit in enumerate(time_limits):
        lanes = _run_time_limit(physics, resets, actions, time_limit, steps, reset_penalty,
                                threads)
        account = lanes.account
        hits[i], timeouts[i] = account.goals, account.total_timeouts
        env_steps[i] = account.total_env_steps
    return hits, timeouts, env_steps


class _Lanes:
    """The runs (one per seed, a lane) of one time limit: their minimum-time accounting, the
    index of each one's next reset state, and the goal it keeps."""

    def __init__(self, n: int, time_limit: int, reset_penalty: int) -> None:
        self.account = MinimumTimeAccount(time_limit, reset_penalty, lanes=n)
        self.next_reset = np.zeros(n, dtype=np.int64)
        self.new_goal = np.ones(n, dtype=bool)  # the next reset draws a new goal
        self.goals: list[np.ndarray | None] = [None] * n


def _run_time_limit(
    physics: BatchPhysics, resets: Resets, actions: np.ndarray, time_limit: int, steps: int,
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
    n = actions.shape[0]
    if time_limit <= CHUNK:
        k_steps, per_lane = time_limit, CHUNK // time_limit
    else:
        k_steps, per_lane = math.ceil(time_limit / math.ceil(time_limit / CHUNK)), 1
    sims = MuJoCoSims(physics, n * per_lane, threads)
    lanes = _Lanes(n, time_limit, reset_penalty)
    account = lanes.account
    live = np.arange(n)
    while live.size:
        segments = _segments(account, live, per_lane, steps)
        ids = _reset(lanes, live, segments, per_lane, resets, sims)
        # Segment i of a lane steps the actions after i whole sub-episodes of K steps.
        offsets = np.concatenate([np.arange(m) * k_steps for m in segments])
        cursor = np.repeat(account.total_env_steps[live], segments) + offsets
        chunk = actions[np.repeat(live, segments)[:, None], cursor[:, None] + np.arange(k_steps)]
        hit = physics.goal_test(sims.rollout(ids, chunk))[0]
        first_row = np.cumsum(segments) - segments  # row of each lane's segment 0
        going = np.arange(live.size)
        for i in range(per_lane):
            going = going[segments[going] > i]
            if not going.size:
                break
            timed_out = _advance(lanes, live[going], hit[first_row[going] + i], steps)
            going = going[timed_out & (account.steps[live[going]] < steps)]
        live = live[account.steps[live] < steps]
    return lanes


def _segments(account: MinimumTimeAccount, live: np.ndarray, per_lane: int,
              steps: int) -> np.ndarray:
    """Segments per live lane this round: at most `per_lane`, and no more than

    * its budget can start (sub-episode i starts only if i timeouts, of T + P each, leave
      budget), and
    * about half the sub-episodes it is expected to go without a hit (from its own hit rate so
      far, (hits + 1) / (sub-episodes + 2)): the segments after a hit are wasted.
    """
    if per_lane == 1:
        return np.ones(live.size, dtype=np.int64)
    left = steps - account.steps[live]
    hits = account.goals[live]
    hit_rate = (hits + 1) / (hits + account.total_timeouts[live] + 2)
    bet = np.ceil(0.5 / hit_rate).astype(np.int64)
    per_sub_episode = account.time_limit + account.reset_penalty
    return np.minimum(np.minimum(per_lane, bet), -(-left // per_sub_episode))


def _reset(lanes: _Lanes, live: np.ndarray, segments: np.ndarray, per_lane: int,
           resets: Resets, sims: MuJoCoSims) -> np.ndarray:
    """Load the reset states of the lanes that start sub-episodes; the simulations to step.

    Simulation ``lane * per_lane + i`` holds segment i of a lane. A lane in the middle of a
    sub-episode (since its reset > 0 steps, only with one segment) keeps its state.
    """
    ids = []
    since_reset = lanes.account.sub_episode_steps
    for lane, count in zip(live, segments, strict=True):
        first = lane * per_lane
        lane_ids = np.arange(first, first + count)
        ids.append(lane_ids)
        if since_reset[lane] > 0:
            continue
        k = int(lanes.next_reset[lane])
        sims.load(lane_ids, resets.states(lane, k, int(count)))
        if lanes.new_goal[lane]:
            lanes.goals[lane] = resets.goal(lane, k)
        sims.set_goal(lane_ids, lanes.goals[lane])
    return np.concatenate(ids)


def _advance(lanes: _Lanes, ids: np.ndarray, hit: np.ndarray, steps: int) -> np.ndarray:
    """Book one segment per lane: the steps up to its first event, and the event.

    The window is what the lane may step in the segment: up to the time limit and up to the
    end of its budget (steps are taken while the budget used is below `steps`, and no step
    before the time limit's costs more than 1). A hit at the time limit's step is a hit.
    Returns which lanes timed out.
    """
    account = lanes.account
    k_steps = hit.shape[1]
    since_reset = account.sub_episode_steps[ids]
    lanes.next_reset[ids] += since_reset == 0  # this segment used a reset state
    to_timeout = account.time_limit - since_reset
    window = np.minimum(np.minimum(k_steps, to_timeout), steps - account.steps[ids])
    in_window = hit & (np.arange(k_steps) < window[:, None])
    got_hit = in_window.any(axis=1)
    taken = np.where(got_hit, in_window.argmax(axis=1) + 1, window)
    # The minimum-time accounting: a lane without a hit whose window reaches the time limit
    # times out (a goal-keeping reset next), one with a hit starts a new task episode.
    got_hit, timed_out = account.record(got_hit, ids, taken)
    event = got_hit | timed_out
    account.reset(ids[event], keep_goal=timed_out[event])
    lanes.new_goal[ids] = np.where(event, got_hit, lanes.new_goal[ids])
    return timed_out
