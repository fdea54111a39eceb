"""Speed of the target-hit diagnostic: the fast path against a plain loop with SAC's actor.

    python bench/hits.py [--env reacher-hard] [--time-limits 10,100,1000] [--seeds 2]
                         [--steps 20000] [--threads 2] [--no-full]

On one grid (by default 3 time limits x 2 seeds x 20K steps, so the baseline takes about a
minute) it times, in one run:

* fast: `mintime.hits.count_hits(..., fast=True)`, the batched MuJoCo path;
* generic: `count_hits(..., fast=False)`, the Gymnasium env stepped one step at a time with
  NumPy-drawn actions (the reference the fast path must equal; checked here too);
* sac loop: the paper's way, a plain loop through the Gymnasium env that asks
  `SAC(obs_dim, act_dim, SACConfig(), seed=s).act(obs)` for every action (its initial policy is
  exactly tanh(N(0, I)); torch on one thread). Its draws come from torch, so its hit counts
  are comparable in distribution only.

Each row reports the env steps it took, measured (nothing is extrapolated), and the fast path's
speed-up over it. The fast path runs on 1 and on `--threads` MuJoCo threads, `--repeats` times
each (the median counts: a run of a second suffers most from a busy machine). The issue's bar:
fast >= 20x the SAC loop on 2 cores (aim: 50x). Then the fast path's wall time for the full
protocol (10 time limits x 30 seeds x 20K steps).
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import numpy as np
import torch

warnings.filterwarnings("ignore")
# A script owns its process: headless MuJoCo rendering (EGL) unless MUJOCO_GL says otherwise,
# set before anything imports mujoco (the library leaves it to its caller).
os.environ.setdefault("MUJOCO_GL", "egl")
torch.set_num_threads(1)

import mintime  # noqa: E402
from mintime import hits  # noqa: E402


def sac_loop(env_id: str, time_limits: list[int], seeds: int, steps: int,
             reset_penalty: int) -> tuple[int, float, np.ndarray]:
    """(env steps, seconds, target hits per time limit and seed) of the paper-style loop."""
    from mintime.agents.sac import SAC, SACConfig

    counts = np.zeros((len(time_limits), seeds), dtype=np.int64)
    total = 0
    start = time.perf_counter()
    for i, time_limit in enumerate(time_limits):
        for seed in range(seeds):
            env = mintime.make(env_id, formulation="min-time", time_limit=time_limit,
                               reset_penalty=reset_penalty, seed=seed)
            agent = SAC(env.observation_space.shape[0], env.action_space.shape[0], SACConfig(),
                        seed=seed)
            obs, _ = env.reset()
            used = 0
            while used < steps:
                obs, _, terminated, truncated, _ = env.step(agent.act(obs))
                used += 1
                total += 1
                if terminated:
                    counts[i, seed] += 1
                if truncated:
                    used += reset_penalty
                if terminated or truncated:
                    obs, _ = env.reset()
    return total, time.perf_counter() - start, counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="reacher-hard")
    parser.add_argument("--time-limits", default="10,100,1000")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--reset-penalty", type=int, default=20)
    parser.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1),
                        help="MuJoCo threads of the fast path (default: 2)")
    parser.add_argument("--repeats", type=int, default=3, help="fast-path runs (median)")
    parser.add_argument("--no-full", action="store_true", help="skip the full protocol")
    args = parser.parse_args()
    time_limits = [int(t) for t in args.time_limits.split(",")]
    grid = dict(time_limits=time_limits, seeds=args.seeds, steps=args.steps,
                reset_penalty=args.reset_penalty)

    print(f"{args.env}: time limits {time_limits} x {args.seeds} seeds x {args.steps:,} steps, "
          f"reset penalty {args.reset_penalty}; {os.cpu_count()} CPUs, fast path on "
          f"{args.threads} MuJoCo threads, torch on 1 thread")
    mintime.make(args.env).close()  # import dm_control and compile the model once, for all paths
    fast_runs = {}
    for threads in sorted({1, args.threads}):
        runs = []
        for _ in range(args.repeats):  # the fast path is short, so load spikes hit it hardest
            start = time.perf_counter()
            result = hits.count_hits(args.env, **grid, fast=True, threads=threads)
            runs.append(time.perf_counter() - start)
        fast_runs[threads] = (result, float(np.median(runs)))
    start = time.perf_counter()
    generic = hits.count_hits(args.env, **grid, fast=False)
    generic_s = time.perf_counter() - start
    sac_steps, sac_s, sac_hits = sac_loop(args.env, time_limits, args.seeds, args.steps,
                                          args.reset_penalty)
    fast, fast_s = fast_runs[args.threads]
    identical = all(np.array_equal(getattr(f, k), getattr(generic, k))
                    for f, _ in fast_runs.values()
                    for k in ("target_hits", "timeouts", "env_steps"))

    fast_steps = int(fast.env_steps.sum())
    rate = fast_steps / fast_s
    rows = [(f"fast, {t} thread{'s' * (t > 1)} (median of {args.repeats})",
             int(r.env_steps.sum()), s, r.mean()) for t, (r, s) in fast_runs.items()]
    rows += [("generic (Gymnasium env)", int(generic.env_steps.sum()), generic_s,
              generic.mean()),
             ("sac loop (env + SAC actor)", sac_steps, sac_s, sac_hits.mean(axis=1))]
    print(f"\n{'path':<32} {'env steps':>10} {'wall s':>8} {'steps/s':>10} {'fast is':>8}  "
          f"mean hits per time limit")
    for name, n, seconds, means in rows:
        speedup = rate / (n / seconds)
        print(f"{name:<32} {n:>10,} {seconds:>8.2f} {n / seconds:>10,.0f} {speedup:>7.1f}x  "
              f"{np.round(means, 2).tolist()}")
    ratio = rate / (sac_steps / sac_s)
    verdict = "meets" if ratio >= 20 else "MISSES"
    print(f"\n'fast is' compares the fast path on {args.threads} thread(s) with each row.")
    print(f"fast == generic (hits, timeouts, env steps): {identical}")
    print(f"fast vs sac loop: {ratio:.1f}x ({verdict} the 20x bar; aim 50x)")

    if not args.no_full:
        full = hits.count_hits(args.env, hits.DEFAULT_TIME_LIMITS, hits.DEFAULT_SEEDS,
                               steps=hits.DEFAULT_STEPS, reset_penalty=args.reset_penalty,
                               fast=True, threads=args.threads)
        n = int(full.env_steps.sum())
        print(f"full protocol, fast path: {len(full.time_limits)} time limits x "
              f"{len(full.seeds)} seeds x {full.steps:,} steps = {n:,} env steps in "
              f"{full.wall_time:.1f} s ({n / full.wall_time:,.0f} steps/s)")


if __name__ == "__main__":
    main()
