"""Stacked seeds against separate processes: aggregate env steps/s, side by side in one run.

    python bench/stacked.py [--stacks 1,4,8,30] [--steps 200] [--warmup 1000] [--parallel 2]
                            [--threads 2] [--device cpu|cuda|auto] [--out DIR] [--json PATH]
    python bench/stacked.py --device cuda            # the GPU rows: N = 1, 8, 30, 90

For each stack size N, reacher-easy min-time at the paper's settings (Appendix A.1: MLPs
[512, 512], batch 256, one update every 2 env steps, 1000 warm-up steps), seeds 0..N-1:

* stacked: ``mintime.training.train_stacked(config, seeds, run_dirs, quiet=True)`` in this
  process, all N seeds as one learner on ``--threads`` torch threads;
* separate: N ordinary ``mintime train --config C --seed k`` processes, P = min(N,
  ``--parallel``) at a time, each with ``--threads // P`` threads (so both sides use the same
  cores: N = 1 is one ordinary run on all threads), all N of them with the same step count.
  ``--separate-upto`` skips this side above that N (default: every N on CPU, N <= 8 on CUDA,
  where each process pays its own CUDA start).

Both sides run the same ``config.yaml`` (budget counted in env steps, so every seed runs exactly
``--warmup + --steps`` env steps; no snapshot or checkpoint inside the run; a metrics row every
``--log-every`` env steps).

What is measured, identically for both sides: the *updating phase* only, from each seed's own
``metrics.csv``: between its first row with ``updates > 0`` and its last row, ``d_env`` env steps
in ``d_wall`` seconds (the run's own ``wall_time`` column). Process start, warm-up, the final
checkpoint and the learning-curve plot are outside it. Aggregate steps/s =
``concurrency * sum(d_env) / sum(d_wall)``: concurrency N for the stack (its N seeds advance
together on one clock), ``min(N, --parallel)`` for the separate processes (that many update at
once; the rest wait their turn), i.e. total env steps over total time of the steady state.
End-to-end rates (all env steps, warm-up included, over the whole wall time of each side,
process starts included) are in the JSON for reference.

The arithmetic floor: the matrix-multiply FLOPs of one seed's update (``update_flops`` in
``bench/sac_updates.py``, counted from the network sizes as ``SAC.update`` does its products:
one actor pass over [s'; s], target and online critic passes, the critics' weight and input
gradients, the actor loss's critic pass with input gradients only, the actor's backward) times
N, over this machine's best measured ``torch.bmm`` rate on the stacked update's own shapes
(critics ``(2N, B, 512) @ (2N, 512, 512)``, the actor ``(N, 2B, 512) @ (N, 512, 512)``, the
transposed products of the backward) at ``--threads``. That gives the best possible
seed-updates/s, and x ``update_every`` the best possible env steps/s with free envs, acting and
optimisers ("% of floor" = measured stacked / floor). Elementwise work is not in the floor, so
100% is unreachable.

Profile of a stacked cycle (every stacked row; the timers cost a few perf_counter calls per env
step): the stack's N envs are N ordinary envs stepped one after another; this script wraps the
task's env class (``step`` and ``reset``), ``SAC.act`` and ``SAC.update`` with timers and
reports, over the updating phase (first update to the last timed call), the share of wall time
in env stepping, acting, updating, and the rest (the loop: replay, accounting, logs). Nothing is
synchronised for it (that would change the rate): on CUDA "update" is the kernels' launch and
the GPU's work shows up where the loop next waits for it (``act`` copies actions back).

Timings are noisy on a shared machine (the background load hits both sides alike, as they run
one after the other per N): compare the ratio, not the absolute. On an *oversubscribed* machine
(more runnable processes than cores) a torch process with 2 threads can run 5x slower than with
1: its OpenMP threads spin at every parallel region waiting for a partner that is descheduled.
``OMP_WAIT_POLICY=PASSIVE`` in the environment (both sides inherit it; the header and the JSON
say which was used) makes them sleep instead, which is what the measurement on a loaded machine
needs.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import torch

from mintime.agents.sac import SAC  # the class whose act/update the profile times
from sac_updates import update_flops  # bench/ is this script's folder: the one FLOP count

warnings.filterwarnings("ignore")

# Appendix A.1 of the paper: MLPs [512, 512], batch 256, one update every 2 env steps, 1000
# warm-up steps.
HIDDEN, BATCH, UPDATE_EVERY, WARMUP = (512, 512), 256, 2, 1000
ENV, FORMULATION = "reacher-easy", "min-time"
CPU_STACKS, CUDA_STACKS = (1, 4, 8, 30), (1, 8, 30, 90)
CPU_STEPS, CUDA_STEPS = 200, 2000  # measured env steps per seed after the warm-up
CUDA_SEPARATE_UPTO = 8


# -------------------------------------------------------------------------------- the floor
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bmm_rate(n: int, device: torch.device, seconds: float = 1.0) -> float:
    """Best FLOP/s of ``torch.bmm`` on the stacked update's big shapes for a stack of ``n``:
    the critics' forward, input and weight gradients ``(2n, ...)`` and the actor's forward over
    [s'; s] ``(n, 2B, ...)``, each with the hidden layer's 512 x 512 weights. The best of short
    windows (at least 3 products each) over ``seconds``: on a shared machine the floor is what
    the cores do when they are free."""
    h = HIDDEN[0]

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(shape, device=device)

    shapes = [
        (rand(2 * n, BATCH, h), rand(2 * n, h, h)),  # critics forward
        (rand(2 * n, BATCH, h), rand(2 * n, h, h).transpose(1, 2)),  # input grad: dz @ W^T
        (rand(2 * n, BATCH, h).transpose(1, 2), rand(2 * n, BATCH, h)),  # weight grad h^T dz
        (rand(n, 2 * BATCH, h), rand(n, h, h)),  # actor forward over [s'; s]
    ]
    best = 0.0
    for x, w in shapes:
        flops = 2 * x.shape[0] * x.shape[1] * x.shape[2] * w.shape[2]
        out = torch.bmm(x, w)
        torch.bmm(x, w, out=out)
        _sync(device)
        end = time.perf_counter() + seconds / len(shapes)
        while True:
            calls, start = 0, time.perf_counter()
            while calls < 3 or time.perf_counter() - start < 0.02:
                torch.bmm(x, w, out=out)
                calls += 1
            _sync(device)
            now = time.perf_counter()
            best = max(best, flops * calls / (now - start))
            if now > end:
                break
    return best


# -------------------------------------------------------------------------------- measuring
def updating_phase(run_dir: Path) -> tuple[int, float, int, float]:
    """``(d_env, d_wall, env_steps, wall_time)`` of one seed's run: env steps and seconds
    between its first ``metrics.csv`` row with updates and its last row, and the run's totals
    from ``summary.json``."""
    from mintime.files import read_csv

    rows = [r for r in read_csv(run_dir / "metrics.csv") if int(r["updates"]) > 0]
    if len(rows) < 2:
        raise SystemExit(f"{run_dir}: fewer than two metrics rows after the warm-up "
                         f"(raise --steps or lower --log-every)")
    first, last = rows[0], rows[-1]
    summary = json.loads((run_dir / "summary.json").read_text())
    return (int(last["env_steps"]) - int(first["env_steps"]),
            float(last["wall_time"]) - float(first["wall_time"]),
            int(summary["env_steps"]), float(summary["wall_time"]))


def aggregate(dirs: list[Path], concurrency: int) -> float:
    """Aggregate env steps/s of the updating phase: ``concurrency * sum(d_env) / sum(d_wall)``."""
    phases = [updating_phase(d) for d in dirs]
    return concurrency * sum(p[0] for p in phases) / sum(p[1] for p in phases)


class CycleProfile:
    """Timers around the task's env ``step``/``reset``, ``SAC.act`` and ``SAC.update`` (the
    class attributes, so whatever builds the stack's lanes and agent is timed), counted from
    the first update on."""

    def __init__(self, env_class: type) -> None:
        self.patches = [(env_class, "step", "env"), (env_class, "reset", "env"),
                        (SAC, "act", "act"), (SAC, "update", "update")]
        self.originals = [getattr(cls, name) for cls, name, _ in self.patches]
        self.seconds = {"env": 0.0, "act": 0.0, "update": 0.0}
        self.calls = {"env": 0, "act": 0, "update": 0}
        self.start: float | None = None
        self.end = 0.0

    def _timed(self, fn: Any, what: str) -> Any:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            if what == "update" and self.start is None:
                self.start = time.perf_counter()
            t0 = time.perf_counter()
            out = fn(*args, **kwargs)
            t1 = time.perf_counter()
            if self.start is not None:
                self.seconds[what] += t1 - t0
                self.calls[what] += 1
                self.end = t1
            return out

        return timed

    def __enter__(self) -> CycleProfile:
        for (cls, name, what), fn in zip(self.patches, self.originals, strict=True):
            setattr(cls, name, self._timed(fn, what))
        return self

    def __exit__(self, *exc: Any) -> None:
        for (cls, name, _), fn in zip(self.patches, self.originals, strict=True):
            setattr(cls, name, fn)

    def shares(self, n: int) -> dict[str, Any]:
        wall = self.end - self.start if self.start is not None else 0.0
        if wall <= 0 or self.calls["env"] == 0:
            return {"wall_s": wall, "note": "env steps or updates not seen by the timers"}
        parts = {k: v / wall for k, v in self.seconds.items()}
        parts["other"] = 1.0 - sum(parts.values())
        cycles = self.calls["env"] / n  # one env step per seed per cycle (resets included)
        return {"wall_s": wall, "share": parts, "ms_per_cycle": 1e3 * wall / cycles,
                "calls": dict(self.calls)}


def run_stacked(config: Any, n: int, root: Path, env_class: type) -> dict[str, Any]:
    """Seeds ``0..n-1`` of ``config`` as one stack in this process, its cycle profiled."""
    from mintime.training import train_stacked

    dirs = [root / f"seed={k}" for k in range(n)]
    with CycleProfile(env_class) as profile:
        start = time.perf_counter()
        status = train_stacked(config, list(range(n)), dirs, quiet=True)
        wall = time.perf_counter() - start
    if any(status.values()):
        raise SystemExit(f"stacked N={n}: exit statuses {status}")
    return {"steps_per_s": aggregate(dirs, n), "end_to_end": _end_to_end(dirs, wall),
            "profile": profile.shares(n), "stack_json": _stack_json(dirs[0])}


def run_separate(config_file: Path, n: int, root: Path, parallel: int,
                 threads: int) -> dict[str, Any]:
    """``n`` ordinary runs, ``parallel`` at a time, each on ``threads`` torch threads."""
    dirs = [root / f"seed={k}" for k in range(n)]

    def one(k: int) -> None:
        command = [sys.executable, "-m", "mintime", "train", "--config", str(config_file),
                   "--seed", str(k), "--threads", str(threads), "--run-dir", str(dirs[k]),
                   "--quiet"]
        done = subprocess.run(command, capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"separate seed {k}: exit {done.returncode}: "
                             f"{done.stderr.strip()[-500:]}")

    start = time.perf_counter()
    with ThreadPoolExecutor(parallel) as pool:
        list(pool.map(one, range(n)))
    wall = time.perf_counter() - start
    return {"steps_per_s": aggregate(dirs, parallel), "end_to_end": _end_to_end(dirs, wall),
            "processes_at_once": parallel, "threads_each": threads}


def _end_to_end(dirs: list[Path], wall: float) -> float:
    return sum(updating_phase(d)[2] for d in dirs) / wall


def _stack_json(run_dir: Path) -> Any:
    path = run_dir / "stack.json"
    return json.loads(path.read_text()) if path.is_file() else None


# -------------------------------------------------------------------------------- main
def _sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(s) for s in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N,N,... got {text!r}") from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"stack sizes must be positive, got {text!r}")
    return sizes


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stacks", type=_sizes, default=None,
                        help="stack sizes N (default: 1,4,8,30 on CPU, 1,8,30,90 on CUDA)")
    parser.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                        help="torch threads of the stack; each separate process gets "
                             "threads // min(N, parallel) (at least 1)")
    parser.add_argument("--parallel", type=int, default=2,
                        help="separate processes at a time")
    parser.add_argument("--steps", type=int, default=None,
                        help=f"env steps per seed measured after the warm-up (default "
                             f"{CPU_STEPS} on CPU, {CUDA_STEPS} on CUDA)")
    parser.add_argument("--warmup", type=int, default=WARMUP,
                        help="warm-up env steps before the first update [Appendix A.1]")
    parser.add_argument("--log-every", type=int, default=50,
                        help="metrics rows every this many env steps")
    parser.add_argument("--separate-upto", type=int, default=None,
                        help="run the separate-process side only for N up to this (default: "
                             f"every N on CPU, {CUDA_SEPARATE_UPTO} on CUDA)")
    parser.add_argument("--sides", choices=("both", "stacked", "separate"), default="both")
    parser.add_argument("--out", type=Path, default=None,
                        help="scratch folder for the runs (its stacked-N*, separate-N* "
                             "subfolders are replaced); default: a temporary folder")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    args = parser.parse_args(argv)
    for name in ("threads", "parallel", "steps", "log_every"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1, got {value}")
    if args.warmup < BATCH:
        parser.error(f"--warmup must be at least the batch size {BATCH}, got {args.warmup}")
    if args.device == "auto":
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device here")
    cuda = args.device == "cuda"
    args.stacks = args.stacks or (CUDA_STACKS if cuda else CPU_STACKS)
    args.steps = args.steps or (CUDA_STEPS if cuda else CPU_STEPS)
    if args.separate_upto is None:
        args.separate_upto = CUDA_SEPARATE_UPTO if cuda else max(args.stacks)
    return args


def bench_config(args: argparse.Namespace) -> Any:
    from mintime.config import TrainConfig

    total = args.warmup + args.steps
    return TrainConfig(env=ENV, formulation=FORMULATION, batch_size=BATCH,
                       update_every=UPDATE_EVERY, warmup=args.warmup, steps=total,
                       budget_counter="env_steps", log_every=args.log_every,
                       save_every=10 * total, checkpoint_every=10 * total,
                       device=args.device, threads=args.threads,
                       mode="sync").replace(hidden=HIDDEN)


def fmt(value: float | None, spec: str = ",.1f") -> str:
    return "-" if value is None else format(value, spec)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    import mintime
    from mintime.config import dump_config

    device = torch.device(args.device)
    torch.set_num_threads(args.threads)
    config = bench_config(args)
    env = mintime.make(ENV, formulation=FORMULATION, seed=0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env_class = type(env)
    flops = update_flops(obs=obs_dim, act=act_dim, hidden=HIDDEN, batch=BATCH)["total"]

    scratch = None if args.out is not None else tempfile.TemporaryDirectory(prefix="stacked-")
    out = args.out if args.out is not None else Path(scratch.name)
    out.mkdir(parents=True, exist_ok=True)
    config_file = out / "config.yaml"
    config_file.write_text(dump_config(config))

    print(f"torch {torch.__version__}, device {args.device}"
          + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else "")
          + f", {args.threads} threads (separate: min(N, {args.parallel}) processes at a time, "
          f"{args.threads} threads over them); {ENV} {FORMULATION}, hidden {list(HIDDEN)}, "
          f"batch {BATCH}, update every {UPDATE_EVERY}; {args.warmup} warm-up + {args.steps} "
          f"measured env steps per seed; OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}",
          flush=True)
    print(f"FLOPs per seed-update {flops / 1e9:.3f} GFLOP (x N per stacked update)", flush=True)

    rows = []
    try:
        for n in args.stacks:
            rate = bmm_rate(n, device)
            floor_updates = rate / flops  # seed-updates/s, whatever N
            row: dict[str, Any] = {"n": n, "bmm_flops_per_s": rate,
                                   "floor_seed_updates_per_s": floor_updates,
                                   "floor_steps_per_s": floor_updates * UPDATE_EVERY}
            if args.sides in ("both", "stacked"):
                root = out / f"stacked-N{n}"
                shutil.rmtree(root, ignore_errors=True)
                row["stacked"] = run_stacked(config, n, root, env_class)
            if args.sides in ("both", "separate") and n <= args.separate_upto:
                root = out / f"separate-N{n}"
                shutil.rmtree(root, ignore_errors=True)
                at_once = min(n, args.parallel)
                row["separate"] = run_separate(config_file, n, root, at_once,
                                               max(1, args.threads // at_once))
            rows.append(row)
            print(f"  N={n}: bmm {rate / 1e9:.1f} GFLOP/s; "
                  + ", ".join(f"{side} {row[side]['steps_per_s']:,.1f} steps/s"
                              for side in ("stacked", "separate") if side in row), flush=True)
    finally:
        if scratch is not None:
            scratch.cleanup()

    print()
    print("| N | stacked steps/s | separate steps/s | stacked/separate | floor steps/s "
          "| % of floor |")
    print("|---|-----------------|------------------|------------------|---------------"
          "|------------|")
    for row in rows:
        stacked = row.get("stacked", {}).get("steps_per_s")
        separate = row.get("separate", {}).get("steps_per_s")
        ratio = stacked / separate if stacked and separate else None
        floor = row["floor_steps_per_s"]
        row["ratio"] = ratio
        print(f"| {row['n']} | {fmt(stacked)} | {fmt(separate)} | {fmt(ratio, '.2f')}"
              f"{'x' if ratio else ''} | {fmt(floor, ',.0f')} "
              f"| {fmt(100 * stacked / floor if stacked else None, '.0f')}"
              f"{'%' if stacked else ''} |")

    profiled = [r for r in rows if "share" in r.get("stacked", {}).get("profile", {})]
    if profiled:
        print()
        print("stacked cycle, updating phase: share of wall time")
        print("| N | env steps | act | update | other | ms/cycle |")
        print("|---|-----------|-----|--------|-------|----------|")
        for row in profiled:
            p = row["stacked"]["profile"]
            s = p["share"]
            print(f"| {row['n']} | {100 * s['env']:.1f}% | {100 * s['act']:.1f}% "
                  f"| {100 * s['update']:.1f}% | {100 * s['other']:.1f}% "
                  f"| {p['ms_per_cycle']:.1f} |")

    if args.json is not None:
        result = {"torch": torch.__version__, "device": args.device, "threads": args.threads,
                  "parallel": args.parallel,
                  "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
                  "warmup": args.warmup, "steps": args.steps, "env": ENV,
                  "formulation": FORMULATION, "hidden": list(HIDDEN), "batch": BATCH,
                  "update_every": UPDATE_EVERY, "flops_per_seed_update": flops, "rows": rows}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
