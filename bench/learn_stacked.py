"""Issue 16's first multi-seed result: minimum-time reacher-easy with the default velocity bound
(0.5, 1.2), time limit 1000, reset penalty 20, Appendix A.1 settings, 4 seeds as one stack
(`mintime.training.train_stacked`), 200K steps.

    python bench/learn_stacked.py --out bench/results/learn_stacked          # train (resumable)
    python bench/learn_stacked.py --out bench/results/learn_stacked --report # the table so far

The same command continues a stopped run (the group resumes from its last checkpoint). The
report gives, per seed, the mean task-episode length of the episodes that ended in each 20K-step
block (by `step`, with the count in brackets) and over its last 20 episodes, then the mean across
seeds with Student's t 95% CI (`mintime.stats.mean_ci95`) of the seeds that have a value.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

BLOCK = 20_000


def train(out: Path, seeds: list[int], steps: int, threads: int) -> None:
    from mintime.config import TrainConfig
    from mintime.training import train_stacked

    config = TrainConfig().replace(env="reacher-easy", formulation="min-time", time_limit=1000,
                                   reset_penalty=20, steps=steps, threads=threads)
    print(train_stacked(config, seeds, [out / f"seed={s}" for s in seeds]))


def report(out: Path) -> None:
    from mintime.files import read_csv
    from mintime.stats import mean_ci95

    seeds = sorted(int(p.name.split("=")[1]) for p in out.glob("seed=*"))
    episodes = {s: read_csv(out / f"seed={s}" / "episodes.csv") for s in seeds}
    reached = min(int(read_csv(out / f"seed={s}" / "metrics.csv")[-1]["step"]) for s in seeds)
    blocks = -(-reached // BLOCK)
    table = {}
    for s in seeds:
        lengths: list[list[float]] = [[] for _ in range(blocks)]
        for row in episodes[s]:
            block = (int(row["step"]) - 1) // BLOCK
            if block < blocks:
                lengths[block].append(float(row["length"]))
        last = [float(r["length"]) for r in episodes[s][-20:]]
        table[s] = ([float(np.mean(x)) if x else np.nan for x in lengths],
                    [len(x) for x in lengths], float(np.mean(last)) if last else np.nan,
                    len(episodes[s]))
    print(f"steps reached by every seed: {reached:,} (a last block may be partial)")
    head = " | ".join(f"{b * 20}-{(b + 1) * 20}K" for b in range(blocks))
    print(f"| seed | episodes | {head} | last 20 |")
    print("|" + "---|" * (blocks + 3))
    for s in seeds:
        means, counts, last, n = table[s]
        cells = " | ".join("-" if np.isnan(m) else f"{m:,.0f} ({c})"
                           for m, c in zip(means, counts, strict=True))
        print(f"| {s} | {n} | {cells} | {last:,.0f} |")
    cells = []
    for b in range(blocks + 1):
        values = np.array([table[s][0][b] if b < blocks else table[s][2] for s in seeds])
        values = values[~np.isnan(values)]
        if len(values) >= 2:
            mean, low, high = (float(v) for v in mean_ci95(values))
            cells.append(f"{mean:,.0f} [{low:,.0f}, {high:,.0f}] (n={len(values)})")
        else:
            cells.append("-")
    print(f"| mean [95% CI] | | {' | '.join(cells)} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("bench/results/learn_stacked"))
    parser.add_argument("--seeds", default="0,1,2,3")
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--report", action="store_true",
                        help="only report the runs in --out as they stand")
    args = parser.parse_args()
    if not args.report:
        args.out.mkdir(parents=True, exist_ok=True)
        train(args.out, [int(s) for s in args.seeds.split(",")], args.steps, args.threads)
    report(args.out)


if __name__ == "__main__":
    main()
