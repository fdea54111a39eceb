"""The `--kind hits` figure: the initial policy's target hits per time limit (`hits.csv`, written
by `mintime hits`), grouped bars per env, with bootstrap intervals across seeds.

`hits.csv` is read by its columns (`HITS_CSV_COLUMNS`), not through `mintime.hits`: drawing the
figure does not load the diagnostic."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from mintime.errors import UserError
from mintime.figures import new_figure
from mintime.plots.outputs import check_out, csv_row, write_outputs
from mintime.plots.series import CI_METHOD, CONFIDENCE
from mintime.plots.tables import number, read_table

#: The columns of `hits.csv` (written by `mintime hits`) the hit histogram reads.
HITS_CSV_COLUMNS = ("env", "time_limit", "seed", "target_hits")


def find_hits_csvs(paths: Iterable[str | Path]) -> list[Path]:
    """`hits.csv` files: each path itself if it is a file, else every one under it (a `mintime
    hits --out` folder, a run's `hits/`, a folder of them). UserError if none is found."""
    paths = [Path(p) for p in paths]
    found: list[Path] = []
    for path in paths:
        if path.is_file():
            found.append(path)
        elif path.is_dir():
            found.extend(sorted(p for p in path.rglob("hits.csv") if p.is_file()))
        else:
            raise UserError(f"{path} not found")
    if not found:
        raise UserError(f"no hits.csv found in {', '.join(str(p) for p in paths)}")
    unique = {p.resolve(): p for p in found}
    return list(unique.values())


def read_hits(hits_csvs: Sequence[Path]) -> dict[str, dict[int, dict[int, int]]]:
    """Target hits as {env: {time_limit: {seed: hits}}} from `hits.csv` files.

    The same (env, time limit, seed) in two files must have the same count (the diagnostic is
    deterministic; a copy is fine, two different protocols are an error)."""
    counts: dict[str, dict[int, dict[int, int]]] = {}
    source: dict[tuple[str, int, int], Path] = {}
    for path in map(Path, hits_csvs):
        for line, row in enumerate(read_table(path, HITS_CSV_COLUMNS), start=2):
            numbers = [number(path, line, c, row[c]) for c in ("time_limit", "seed",
                                                                 "target_hits")]
            if any(math.isnan(v) or v != int(v) for v in numbers):
                raise UserError(f"{path}, line {line}: time_limit, seed and target_hits must be "
                                f"integers")
            time_limit, seed, hits = map(int, numbers)
            env = row["env"]
            cell = counts.setdefault(env, {}).setdefault(time_limit, {})
            if seed in cell and cell[seed] != hits:
                raise UserError(f"{path} and {source[env, time_limit, seed]} disagree on {env}, "
                                f"time limit {time_limit}, seed {seed} (different protocols?)")
            cell[seed] = hits
            source.setdefault((env, time_limit, seed), path)
    if not counts:
        raise UserError(f"no rows in {', '.join(str(p) for p in hits_csvs)}")
    return counts


def hits_histogram(hits_csvs: Sequence[Path], out_png: Path,
                   title: str | None = None) -> list[dict]:
    """The `--kind hits` figure: mean target hits of the initial policy per time limit, bars
    grouped per env, the time limits as evenly spaced categories, with a 95% bootstrap CI
    across seeds. Returns the CSV rows: group = env, x = time limit, n = seeds."""
    from mintime.stats import bootstrap_ci

    out_png = check_out(out_png)
    counts = read_hits(hits_csvs)
    envs = sorted(counts)
    limits = sorted({t for env in envs for t in counts[env]})
    rows: list[dict] = []
    table: dict[str, dict[int, tuple[int, float, float, float]]] = {}
    for env in envs:
        table[env] = {}
        for t in sorted(counts[env]):
            sample = np.array(list(counts[env][t].values()), dtype=np.float64)
            mean, low, high = (float(v) for v in bootstrap_ci(sample, method=CI_METHOD))
            table[env][t] = (sample.size, mean, low, high)
            rows.append(csv_row(env, t, sample.size, mean, low, high))

    width_in = min(12.0, max(7.0, 0.4 * len(limits) * len(envs) + 2.0))
    fig, ax = new_figure((width_in, 4.5), dpi=100)
    width = 0.8 / len(envs)
    for k, env in enumerate(envs):
        position = {t: i for i, t in enumerate(limits)}
        ts = sorted(table[env])
        x = np.array([position[t] for t in ts]) - 0.4 + width * (k + 0.5)
        n, mean, low, high = (np.array(v) for v in zip(*(table[env][t] for t in ts),
                                                       strict=True))
        sizes = sorted(set(n.tolist()))
        n_text = str(sizes[0]) if len(sizes) == 1 else f"{sizes[0]}-{sizes[-1]}"
        ci = (f"{CONFIDENCE:.0%} bootstrap CI ({CI_METHOD})" if sizes[-1] > 1
              else "mean only (no CI)")
        ax.bar(x, mean, width, color=f"C{k}", alpha=0.85,
               label=f"{env}: n={n_text} seeds, {ci}")
        err = np.vstack([mean - low, high - mean])
        shown = ~np.isnan(err).any(axis=0)
        if shown.any():
            ax.errorbar(x[shown], mean[shown], yerr=err[:, shown], fmt="none", ecolor="black",
                        capsize=3, lw=1)
    ax.set_xticks(np.arange(len(limits)), [str(t) for t in limits])
    ax.set_xlabel("time limit (steps)")
    ax.set_ylabel(hits_label(hits_csvs))
    ax.set_title(title or "target hits of the initial policy per time limit")
    ax.legend(loc="best", fontsize="small")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    write_outputs(out_png, fig, rows, list(map(Path, hits_csvs)))
    return rows


def hits_label(hits_csvs: Sequence[Path]) -> str:
    """"target hits per S steps" when every file's hits.json agrees on S."""
    import json

    budgets = set()
    for path in map(Path, hits_csvs):
        try:
            budgets.add(int(json.loads((path.parent / "hits.json").read_text())["steps"]))
        except (OSError, ValueError, KeyError, TypeError):
            return "target hits"
    return f"target hits per {budgets.pop():,} steps" if len(budgets) == 1 else "target hits"


