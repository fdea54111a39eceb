"""Confidence intervals, from SciPy (one place for the project's statistics)."""

from __future__ import annotations

import numpy as np
from scipy import stats


def mean_ci95(values: np.ndarray, axis: int = -1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and Student's t 95% confidence interval of the mean along `axis`.

    NaN bounds where fewer than two values exist.
    """
    values = np.asarray(values, dtype=np.float64)
    n = values.shape[axis]
    mean = values.mean(axis=axis)
    if n < 2:
        nan = np.full_like(mean, np.nan)
        return mean, nan, nan.copy()
    half = stats.t.ppf(0.975, n - 1) * stats.sem(values, axis=axis)
    return mean, mean - half, mean + half
