"""SAC updates/s of mintime against Stable-Baselines3, side by side, same settings and threads.

    python bench/sac_updates.py [--updates 2000] [--threads N] [--rounds 4] [--compile]
                                [--flush-denormal] [--json PATH]
    python bench/sac_updates.py --stack 1,4,8 [--updates 300] [--rounds 3] [--threads N]
                                [--flush-denormal] [--json PATH]

Both agents use Appendix A.1 of the paper: MLPs [512, 512] ReLU, Adam(3e-4, betas (0.9, 0.999))
for actor, critics and temperature, batch 256, gamma 0.99, tau 0.005, initial temperature 0.1,
target entropy -|A|, on a 6-D observation / 2-D action task, on CPU with the same
``torch.set_num_threads``. Each replay buffer is filled with the same random transitions, then

* SB3: ``model.train(gradient_steps=n, batch_size=256)`` (its own buffer sampling included),
* mintime: ``agent.update(buffer.sample(256))`` n times.

``--updates`` are split into ``--rounds`` rounds that alternate between the two, so background
load hits both alike; the best round of each is reported (the median is in the JSON). Both are
warmed up first. Timings are noisy on a shared machine: compare the ratio, not the absolute.

The arithmetic floor is the matrix-multiply FLOPs of one update (counted analytically below, in
:func:`update_flops`) divided by this machine's measured float32 matmul rate on the update's
own shapes; "floor fraction" = floor time / measured time. Elementwise work (activations, Adam,
Polyak) is memory-bound and not in the floor, so 100% is unreachable.

``--flush-denormal`` calls ``torch.set_flush_denormal(True)`` first thing (so the intra-op
worker threads inherit it), for both sides. Without it, both slow down after ~800 updates on
random data: the Adam moments of dead ReLU units decay into subnormal floats, which the CPU
handles in microcode.

Also measured: ``act()`` latency for a single observation (the loop calls it every env step),
next to SB3's ``predict`` (what ``SAC.learn`` calls).

``--stack N,...`` measures stacked seeds instead (no SB3): for each N, seed-updates/s of one
``SAC(seed=[0..N-1])`` updating on ``(N, 256, ...)`` batches against N ordinary agents updated
one after another on the same batches (the rows), in alternating rounds, best round counted;
``--updates`` is the number of stacked updates per side and N (the singles do N times as many).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

warnings.filterwarnings("ignore")

OBS_DIM, ACT_DIM, BATCH, HIDDEN = 6, 2, 256, (512, 512)
FILL = 10_000  # transitions in each replay buffer
WARMUP = 100  # updates before timing (after a compile, if any)


# -------------------------------------------------------------------------------- FLOP count
def update_flops(obs: int = OBS_DIM, act: int = ACT_DIM, hidden=HIDDEN, batch: int = BATCH):
    """Matrix-multiply FLOPs of one SAC update, the minimum the algorithm needs.

    One linear layer ``(B, i) @ (i, o)`` costs ``f = 2*B*i*o`` forward; its backward costs ``f``
    for the weight gradient plus ``f`` for the input gradient (each only when needed).
    With ``A`` = actor forward FLOPs, ``C`` = both critics' forward FLOPs and ``A1``, ``C1`` their
    first layers' share:

    ====================================  =====================================================
    critic target (no grad)               actor fwd on s' ``A`` + target critics fwd ``C``
    critic loss, fwd + bwd                ``C`` + weight grads ``C`` + input grads ``C - C1``
                                          (the data input needs none)
    policy sample on s, fwd + bwd         ``A`` + weight grads ``A`` + input grads ``A - A1``
    actor loss through the critics        ``C`` + input grads ``C`` (down to the action); no
                                          critic weight grads (SB3 computes another ``C`` there)
    ====================================  =====================================================

    Total ``4A - A1 + 6C - C1``. Biases, activations, the loss and the optimizers are not
    matrix products and are left out.
    """
    actor_sizes = [obs, *hidden, 2 * act]
    critic_sizes = [obs + act, *hidden, 1]

    def fwd(sizes, n_nets=1):
        layer = [n_nets * 2 * batch * i * o for i, o in itertools.pairwise(sizes)]
        return sum(layer), layer[0]

    a, a1 = fwd(actor_sizes)
    c, c1 = fwd(critic_sizes, n_nets=2)
    return {"total": 4 * a - a1 + 6 * c - c1, "sb3_total": 4 * a - a1 + 7 * c - c1}


def matmul_rate(seconds: float = 1.0) -> float:
    """Best float32 FLOP/s of torch.matmul over the update's big shapes (forward, input grad,
    weight grad of a 512x512 layer at batch 256)."""
    h = HIDDEN[0]
    shapes = [
        (torch.randn(BATCH, h), torch.randn(h, h)),  # forward
        (torch.randn(BATCH, h), torch.randn(h, h).t()),  # input gradient: g @ W^T
        (torch.randn(BATCH, h).t(), torch.randn(BATCH, h)),  # weight gradient: x^T @ g
    ]
    best = 0.0
    for x, w in shapes:
        flops = 2 * x.shape[0] * x.shape[1] * w.shape[1]
        for _ in range(10):
            torch.matmul(x, w)
        n, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds / len(shapes):
            for _ in range(20):
                torch.matmul(x, w)
            n += 20
        best = max(best, flops * n / (time.perf_counter() - start))
    return best


# -------------------------------------------------------------------------------- the two sides
def random_transitions(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.standard_normal((n, OBS_DIM)).astype(np.float32),
        "next_obs": rng.standard_normal((n, OBS_DIM)).astype(np.float32),
        "action": rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32),
        "reward": -np.ones(n, dtype=np.float32),
        "terminated": rng.random(n) < 0.01,
    }


def make_sb3(data: dict[str, np.ndarray]):
    import gymnasium as gym
    from stable_baselines3 import SAC as SB3SAC
    from stable_baselines3.common.logger import configure

    class TrivialEnv(gym.Env):
        """6-D observation, 2-D action in [-1, 1]: the env is irrelevant to update speed."""

        observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return np.zeros(OBS_DIM, np.float32), {}

        def step(self, action):
            return np.zeros(OBS_DIM, np.float32), -1.0, False, False, {}

    model = SB3SAC(
        "MlpPolicy",
        TrivialEnv(),
        policy_kwargs=dict(net_arch=[512, 512]),
        learning_rate=3e-4,
        batch_size=BATCH,
        buffer_size=100_000,
        gamma=0.99,
        tau=0.005,
        ent_coef="auto_0.1",
        train_freq=2,
        gradient_steps=1,
        learning_starts=1000,
        device="cpu",
        seed=0,
    )
    model.set_logger(configure(None, []))  # train() logs; no output
    rb = model.replay_buffer
    for i in range(len(data["obs"])):
        rb.add(
            data["obs"][i : i + 1],
            data["next_obs"][i : i + 1],
            data["action"][i : i + 1],
            data["reward"][i : i + 1],
            data["terminated"][i : i + 1],
            [{}],
        )
    return model


def make_mintime(data: dict[str, np.ndarray], compile: bool):
    from mintime.agents.sac import SAC, SACConfig
    from mintime.replay import ReplayBuffer

    agent = SAC(OBS_DIM, ACT_DIM, SACConfig(hidden=HIDDEN, compile=compile), seed=0)
    buffer = ReplayBuffer((OBS_DIM,), ACT_DIM, 100_000, seed=0)
    for i in range(len(data["obs"])):
        buffer.add(
            data["obs"][i],
            data["action"][i],
            float(data["reward"][i]),
            data["next_obs"][i],
            bool(data["terminated"][i]),
        )
    return agent, buffer


def time_call(fn, n: int) -> float:
    """Seconds per call of ``fn`` over ``n`` calls."""
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - start) / n


def act_latency(fn, seconds: float = 1.0) -> float:
    for _ in range(200):
        fn()
    samples = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        samples.append(time_call(fn, 50))
    return statistics.median(samples)


# -------------------------------------------------------------------------------- main
# ------------------------------------------------------------------------- training loop
def loop_rates(steps: int, warmup: int = 1000) -> dict[str, float]:
    """Env steps/s of the whole training loop, mintime's sync `ActorLoop` (what `mintime
    train` runs) vs SB3's `SAC.learn`.

    Both train reacher-easy (min-time, time limit 1000) from scratch for `warmup` + `steps` env
    steps with Appendix A.1's settings (updates every 2 env steps after the warm-up) on the
    threads already set. Construction is outside the timing; mintime's end-of-run snapshot,
    checkpoint and learning curve are inside it.
    """
    import tempfile

    import matplotlib.pyplot  # noqa: F401  (imports outside the timing, for both)
    import torch.utils.tensorboard
    from stable_baselines3 import SAC as SB3SAC

    import mintime
    from mintime.config import TrainConfig
    from mintime.rundir import RunDir
    from mintime.training import build_loop

    total = warmup + steps
    config = TrainConfig(env="reacher-easy", steps=total, warmup=warmup, device="cpu",
                         threads=torch.get_num_threads())
    with tempfile.TemporaryDirectory() as tmp:
        # (own_process: --threads and denormal flushing, as `mintime train` sets them)
        loop = build_loop(config, RunDir.create(Path(tmp) / "run", config), quiet=True,
                          own_process=True)
        start = time.perf_counter()
        loop.train()
        ours = total / (time.perf_counter() - start)

    env = mintime.make("reacher-easy", formulation="min-time", seed=0)
    model = SB3SAC("MlpPolicy", env, policy_kwargs=dict(net_arch=list(HIDDEN)),
                   learning_rate=3e-4, batch_size=BATCH, buffer_size=100_000, gamma=0.99,
                   tau=0.005, ent_coef="auto_0.1", train_freq=2, gradient_steps=1,
                   learning_starts=warmup, device="cpu", seed=0)
    start = time.perf_counter()
    model.learn(total_timesteps=total)
    sb3 = total / (time.perf_counter() - start)
    return {"mintime": ours, "sb3": sb3}


def stack_rates(ns: list[int], updates: int, rounds: int):
    """Seed-updates/s of a stack of N seeds against N single agents, for each N (see --stack);
    yields one row per N as it is measured."""
    from mintime.agents.sac import SAC, SACConfig
    from mintime.replay import Batch

    config = SACConfig(hidden=HIDDEN)
    for n in ns:
        g = torch.Generator().manual_seed(n)
        batches = [
            Batch(torch.randn(n, BATCH, OBS_DIM, generator=g),
                  torch.rand(n, BATCH, ACT_DIM, generator=g) * 2 - 1,
                  -torch.ones(n, BATCH), torch.randn(n, BATCH, OBS_DIM, generator=g),
                  (torch.rand(n, BATCH, generator=g) < 0.01).float())
            for _ in range(8)
        ]
        rows_of = [[Batch(*(t[k] for t in b)) for b in batches] for k in range(n)]
        stack = SAC(OBS_DIM, ACT_DIM, config, seed=list(range(n)))
        singles = [SAC(OBS_DIM, ACT_DIM, config, seed=k) for k in range(n)]

        def stacked(count: int, stack=stack, batches=batches) -> None:
            for i in range(count):
                stack.update(batches[i % len(batches)])

        def separate(count: int, singles=singles, rows_of=rows_of) -> None:
            for i in range(count):
                for agent, rows_k in zip(singles, rows_of, strict=True):
                    agent.update(rows_k[i % len(rows_k)])

        stacked(20)  # warm-up: workspaces, first-touch pages
        separate(20)
        per_round = max(1, updates // rounds)
        times: dict[str, list[float]] = {"stack": [], "separate": []}
        for _ in range(rounds):
            for name, run in (("stack", stacked), ("separate", separate)):
                start = time.perf_counter()
                run(per_round)
                times[name].append((time.perf_counter() - start) / per_round)
        best = {k: min(v) for k, v in times.items()}
        yield {"n": n, "stack_seed_updates_per_s": n / best["stack"],
               "separate_seed_updates_per_s": n / best["separate"],
               "speedup": best["separate"] / best["stack"],
               "stack_ms_per_update": 1e3 * best["stack"],
               "seconds_per_update": times, "updates_per_round": per_round}


def print_stack_rates(ns: list[int], args: argparse.Namespace) -> list[dict[str, Any]]:
    print(f"torch {torch.__version__}, threads {args.threads}, batch {BATCH}, hidden "
          f"{list(HIDDEN)}, obs {OBS_DIM}, act {ACT_DIM}, {args.rounds} rounds x "
          f"{max(1, args.updates // args.rounds)} stacked updates each side"
          + (", flush-denormal" if args.flush_denormal else ""))
    print()
    print("| seeds N | stack: seed-updates/s | N singles in turn: seed-updates/s | speedup |"
          " stack ms/update |")
    print("|---------|-----------------------|-----------------------------------|---------|"
          "-----------------|", flush=True)
    rows = []
    for r in stack_rates(ns, args.updates, args.rounds):
        print(f"| {r['n']:7d} | {r['stack_seed_updates_per_s']:21.1f} | "
              f"{r['separate_seed_updates_per_s']:33.1f} | {r['speedup']:6.2f}x | "
              f"{r['stack_ms_per_update']:15.1f} |", flush=True)
        rows.append(r)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=2000, help="timed updates per side")
    parser.add_argument("--rounds", type=int, default=4, help="alternating timing rounds")
    parser.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads")
    parser.add_argument("--compile", action="store_true", help="mintime with compile=True")
    parser.add_argument(
        "--flush-denormal", action="store_true", help="torch.set_flush_denormal(True), both sides"
    )
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    parser.add_argument("--loop-steps", type=int, default=2000,
                        help="env steps after the 1000 warm-up for the training-loop "
                        "comparison (0 skips it)")
    parser.add_argument("--stack", default=None, metavar="N,N,...",
                        help="stacked seeds instead: a stack of N against N single agents")
    args = parser.parse_args()
    if args.flush_denormal:  # before any parallel op, so the worker threads inherit it
        torch.set_flush_denormal(True)
    torch.set_num_threads(args.threads)
    if args.stack is not None:
        rows = print_stack_rates([int(n) for n in args.stack.split(",")], args)
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps({"torch": torch.__version__, "threads": args.threads,
                                             "flush_denormal": args.flush_denormal,
                                             "rows": rows}, indent=2) + "\n")
        return

    data = random_transitions(FILL)
    sb3 = make_sb3(data)
    agent, buffer = make_mintime(data, args.compile)

    def sb3_updates(n: int) -> None:
        sb3.train(gradient_steps=n, batch_size=BATCH)

    def ours_updates(n: int) -> None:
        for _ in range(n):
            agent.update(buffer.sample(BATCH))

    start = time.perf_counter()
    ours_updates(1)  # a compiled update compiles here
    first_update_s = time.perf_counter() - start
    sb3_updates(WARMUP)
    ours_updates(WARMUP)

    per_round = max(1, args.updates // args.rounds)
    times: dict[str, list[float]] = {"sb3": [], "mintime": []}
    for _ in range(args.rounds):
        times["sb3"].append(time_call(lambda: sb3_updates(per_round), 1) / per_round)
        times["mintime"].append(time_call(lambda: ours_updates(per_round), 1) / per_round)

    rate = matmul_rate()
    flops = update_flops()
    floor_s = flops["total"] / rate

    obs1 = data["obs"][0]
    lat = {
        "mintime act": act_latency(lambda: agent.act(obs1)),
        "mintime act (deterministic)": act_latency(lambda: agent.act(obs1, deterministic=True)),
        "sb3 predict": act_latency(lambda: sb3.predict(obs1, deterministic=False)),
    }

    best = {k: min(v) for k, v in times.items()}
    compiled = args.compile
    rows = []
    for name, label in (("sb3", "stable-baselines3 2.x SAC"), ("mintime", "mintime SAC")):
        s = best[name]
        rows.append(
            {
                "implementation": label + (" (compile)" if compiled and name == "mintime" else ""),
                "updates_per_s": 1.0 / s,
                "ratio_vs_sb3": best["sb3"] / s,
                "ms_per_update": 1e3 * s,
                "median_ms_per_update": 1e3 * statistics.median(times[name]),
                "floor_fraction": floor_s / s,
            }
        )

    import stable_baselines3

    print(
        f"torch {torch.__version__}, stable-baselines3 {stable_baselines3.__version__}, "
        f"threads {args.threads}, batch {BATCH}, hidden {list(HIDDEN)}, "
        f"{args.rounds} rounds x {per_round} updates each side"
        + (", flush-denormal" if args.flush_denormal else "")
    )
    print(
        f"FLOP floor: {flops['total'] / 1e9:.3f} GFLOP/update (SB3 does "
        f"{flops['sb3_total'] / 1e9:.3f}) at {rate / 1e9:.0f} GFLOP/s measured sgemm "
        f"= {1e3 * floor_s:.2f} ms/update ({1 / floor_s:.0f} updates/s)"
    )
    if args.compile:
        print(f"first (compiling) update: {first_update_s:.1f} s")
    print()
    print(f"| {'implementation':<34} | updates/s | vs SB3 | ms/update | floor fraction |")
    print(f"|{'-' * 36}|-----------|--------|-----------|----------------|")
    for r in rows:
        print(
            f"| {r['implementation']:<34} | {r['updates_per_s']:9.1f} | {r['ratio_vs_sb3']:5.2f}x "
            f"| {r['ms_per_update']:9.2f} | {100 * r['floor_fraction']:13.0f}% |"
        )
    print()
    print("| single-observation action            | latency |")
    print("|---------------------------------------|---------|")
    for name, s in lat.items():
        print(f"| {name:<37} | {1e6 * s:4.0f} us |")

    loop = loop_rates(args.loop_steps) if args.loop_steps > 0 else None
    if loop is not None:
        print()
        print(f"training loop, reacher-easy min-time, 1000 warm-up + {args.loop_steps} env steps "
              f"(updates every 2):")
        print("| loop                                  | env steps/s | vs SB3 |")
        print("|---------------------------------------|-------------|--------|")
        print(f"| {'stable-baselines3 SAC.learn':<37} | {loop['sb3']:11.1f} | 1.00x |")
        print(f"| {'mintime train (sync loop)':<37} | {loop['mintime']:11.1f} | "
              f"{loop['mintime'] / loop['sb3']:5.2f}x |")

    if args.json is not None:
        result: dict[str, Any] = {
            "training_loop_steps_per_s": loop,
            "torch": torch.__version__,
            "threads": args.threads,
            "compile": args.compile,
            "flush_denormal": args.flush_denormal,
            "updates_per_round": per_round,
            "rounds": args.rounds,
            "seconds_per_update": times,
            "matmul_flops_per_s": rate,
            "update_flops": flops,
            "floor_s": floor_s,
            "rows": rows,
            "act_latency_s": lat,
            "first_update_s": first_update_s,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
