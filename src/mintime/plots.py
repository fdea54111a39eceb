"""Figures read from run directories (never from a live loop)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def rolling_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last `window` values at each point (fewer at the start)."""
    sums = np.cumsum(np.insert(values, 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(idx - window, 0)
    return (sums[idx] - sums[lo]) / (idx - lo)


def learning_curve(episodes_csv: Path, out_png: Path, title: str, window: int = 20) -> bool:
    """Return per task episode against `step`, with a rolling mean. False if no episodes."""
    from mintime.rundir import read_csv

    rows = read_csv(episodes_csv)
    if not rows:
        return False
    step = np.array([float(r["step"]) for r in rows])
    ret = np.array([float(r["return"]) for r in rows])
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    ax.plot(step, ret, ".", alpha=0.25, label="task episode")
    ax.plot(step, rolling_mean(ret, window), "-", lw=2, label=f"mean of last {window}")
    ax.set_xlabel("step (env steps + reset penalties)")
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = out_png.with_name(out_png.name + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out_png)
    return True
