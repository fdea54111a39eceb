"""Real-time learning on a simulated task: cycle-time percentiles, over-runs and updates/s.

    python bench/realtime.py [--steps 5000] [--dt 0.04] [--env reacher-easy] [--threads 1]
                             [--learner-threads N] [--json PATH]

Three `mintime train` runs, one after the other, each in a fresh process and run directory:

1. `async, real time`: `--mode async --realtime --dt DT` (the issue's target: cycle-time p99
   within 2 ms of dt and at most 0.1% over-runs, over 5,000 steps), with the default cap of
   0.5 updates per env step.
2. `async, uncapped`: the same real-time run with the cap lifted (`--max-updates-per-step
   1000`), so the learner updates as fast as it can next to the 25 Hz actor: the learner
   process's updates/s (from its first update to its last).
3. `sync`: plain synchronous training (one update every 2 env steps between env steps), with
   the same network and batch: its updates/s.
4. `remote-local`: `--mode remote-local --realtime` with a `mintime learner` process on
   loopback (the issue's "same with the remote learner on loopback"); updates/s from the
   learner's summary.
5. `remote`: `--mode remote --realtime` against a `mintime env-server` process on loopback
   (every reset and step a signed request and reply).

`--runs 1,4` picks some of them.

Every run has the paper's networks (Appendix A.1, [512, 512], batch 256) and a warm-up of 1,000
steps, so that updates run for most of the budget. `--steps` smaller than 5,000 gives a quick
run (the over-run criterion is then over fewer cycles). Timings on a shared machine are what
they are: run it on an idle one for numbers to quote.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def run(args: list[str], run_dir: Path) -> dict[str, Any]:
    command = [sys.executable, "-m", "mintime", "train", *args, "--quiet",
               "--run-dir", str(run_dir)]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{done.stderr}")
    return json.loads((run_dir / "summary.json").read_text())


def free_address() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


def with_server(server: list[str], args: list[str], run_dir: Path
                ) -> tuple[dict[str, Any], subprocess.Popen]:
    """A `mintime train` run next to a `mintime learner` / `env-server` process."""
    process = subprocess.Popen([sys.executable, "-m", "mintime", *server, "--quiet"],
                               stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)
    try:
        return run(args, run_dir), process
    finally:
        if server[0] == "env-server":
            process.terminate()
        try:
            process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            process.kill()


def row(name: str, summary: dict[str, Any], dt: float | None) -> dict[str, Any]:
    timing = summary.get("timing") or {}
    wall = summary["wall_time"]
    sync_rate = summary["updates"] / wall if wall else None
    out = {"run": name, "cycles": timing.get("cycles", summary["env_steps"]),
           "updates": summary["updates"],
           "updates_per_second": summary.get("learner_updates_per_second", sync_rate)}
    if dt is not None:
        out.update({
            "cycle_p50_ms": timing["cycle_time_p50"] * 1e3,
            "cycle_p99_ms": timing["cycle_time_p99"] * 1e3,
            "cycle_max_ms": timing["cycle_time_max"] * 1e3,
            "overruns": timing["overruns"],
            "overrun_percent": 100.0 * timing["overrun_fraction"],
            "p99_within_2ms": abs(timing["cycle_time_p99"] - dt) <= 0.002,
            "overruns_at_most_0.1%": timing["overrun_fraction"] <= 0.001,
        })
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--dt", type=float, default=0.04)
    parser.add_argument("--env", default="reacher-easy")
    parser.add_argument("--threads", type=int, default=1, help="actor / sync torch threads")
    parser.add_argument("--learner-threads", type=int, default=None)
    parser.add_argument("--warmup", type=int, default=1000)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--runs", default="1,2,3,4,5", help="which runs, e.g. 1,4")
    args = parser.parse_args()
    runs = {int(r) for r in args.runs.split(",")}

    common = ["--env", args.env, "--steps", str(args.steps), "--warmup", str(args.warmup),
              "--threads", str(args.threads), "--checkpoint-every", str(10 * args.steps),
              "--save-every", str(10 * args.steps)]
    learner = (["--learner-threads", str(args.learner_threads)]
               if args.learner_threads else [])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        realtime = ["--realtime", "--dt", str(args.dt)]
        if 1 in runs:
            summary = run([*common, *learner, "--mode", "async", *realtime], base / "async-rt")
            rows.append(row(f"async, real time (dt {args.dt * 1e3:g} ms)", summary, args.dt))
        if 2 in runs:
            summary = run([*common, *learner, "--mode", "async", *realtime,
                           "--max-updates-per-step", "1000"], base / "async-uncapped")
            rows.append(row("async, real time, uncapped", summary, args.dt))
        if 3 in runs:
            summary = run(common, base / "sync")
            rows.append(row("sync (update every 2 env steps)", summary, None))
        token = ["--token", "bench-token"]
        if 4 in runs:
            address = free_address()
            summary, _ = with_server(
                ["learner", "--listen", address, *token, "--run-dir", str(base / "learner")],
                [*common, "--mode", "remote-local", "--remote", address, *token, *realtime],
                base / "remote-local")
            learned = json.loads((base / "learner" / "summary.json").read_text())
            summary["learner_updates_per_second"] = learned["updates_per_second"]
            summary["updates"] = learned["updates"]
            rows.append(row("remote-local, learner on loopback", summary, args.dt))
        if 5 in runs:
            address = free_address()
            summary, _ = with_server(
                ["env-server", "--listen", address, *token],
                [*common, *learner, "--mode", "remote", "--remote", address, *token, *realtime],
                base / "remote")
            rows.append(row("remote, env server on loopback", summary, args.dt))

    print(f"{args.env}, {args.steps:,} steps, networks [512, 512], batch 256")
    header = f"{'run':<36} {'cycles':>7} {'updates':>8} {'updates/s':>10}"
    print(header + f" {'p50 ms':>7} {'p99 ms':>7} {'max ms':>8} {'over-runs':>10}")
    for r in rows:
        line = f"{r['run']:<36} {r['cycles']:>7,} {r['updates']:>8,} " \
               f"{r['updates_per_second'] or 0:>10.1f}"
        if "cycle_p99_ms" in r:
            line += (f" {r['cycle_p50_ms']:>7.2f} {r['cycle_p99_ms']:>7.2f} "
                     f"{r['cycle_max_ms']:>8.2f} {r['overruns']:>4} ({r['overrun_percent']:.2f}%)")
        print(line)
    print("updates/s: async, from the learner's first update to its last; sync, updates / "
          "wall time of the run (warm-up included)")
    for target in rows:
        if "p99_within_2ms" in target:
            met = target["p99_within_2ms"] and target["overruns_at_most_0.1%"]
            print(f"target (p99 within 2 ms of dt, <= 0.1% over-runs), {target['run']}: "
                  f"{'met' if met else 'NOT met'}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
