"""Steps/s of raw dm_control against mintime's GoalEnv + formulation stack, side by side.

    python bench/env_step.py [--steps 20000] [--rounds 5]

Both step the same pre-drawn uniform random actions and reset when their episode ends
(dm_control: its 1000-step limit; mintime min-time: the time limit 1000 or the goal). Rounds
alternate between the two and the best round of each counts, so background noise hurts both
alike. The issue's bar: the wrapper stack costs at most 15% (ratio >= 0.87).
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import numpy as np

warnings.filterwarnings("ignore")
# A script owns its process: headless MuJoCo rendering (EGL) unless MUJOCO_GL says otherwise,
# set before anything imports mujoco (the library leaves it to its caller).
os.environ.setdefault("MUJOCO_GL", "egl")

import mintime  # noqa: E402

PAIRS = {
    "reacher-hard": ("reacher", "hard"),
    "reacher-easy": ("reacher", "easy"),
    "ball-in-cup": ("ball_in_cup", "catch"),
}


def time_dm_control(domain: str, task: str, actions: np.ndarray) -> float:
    from dm_control import suite

    env = suite.load(domain, task, task_kwargs={"random": 0})
    env.reset()
    start = time.perf_counter()
    for a in actions:
        if env.step(a).last():
            env.reset()
    return len(actions) / (time.perf_counter() - start)


def time_mintime(env_id: str, actions: np.ndarray) -> float:
    env = mintime.make(env_id, formulation="min-time", seed=0)
    env.reset()
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--envs", default="reacher-hard,ball-in-cup")
    args = parser.parse_args()

    rows = []
    for env_id in args.envs.split(","):
        domain, task = PAIRS[env_id]
        actions = np.random.default_rng(0).uniform(-1, 1, (args.steps, 2))
        raw, ours = [], []
        for _ in range(args.rounds):
            raw.append(time_dm_control(domain, task, actions))
            ours.append(time_mintime(env_id, actions))
        rows.append((env_id, max(raw), max(ours)))

    print(f"{'env':<14} {'dm_control steps/s':>19} {'mintime steps/s':>16} {'ratio':>6}")
    for env_id, raw, ours in rows:
        print(f"{env_id:<14} {raw:>19,.0f} {ours:>16,.0f} {ours / raw:>6.2f}")
    print("mintime = mintime.make(ENV, formulation='min-time'); ratio = mintime / dm_control "
          "(required >= 0.87)")


if __name__ == "__main__":
    main()
