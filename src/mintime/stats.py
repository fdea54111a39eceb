"""Confidence intervals, from SciPy (one place for the project's statistics).

- `mean_ci95`: Student's t interval of the mean (the tables of `mintime hits` and `evaluate`).
- `bootstrap_ci`: a seeded bootstrap interval of the mean (`scipy.stats.bootstrap`, BCa by
  default), vectorised over many columns at once: the interval of the figures of `mintime plot`.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy import stats

#: Bootstrap resamples per interval (SciPy's default).
N_RESAMPLES = 9999
#: Elements of one batch of resampled data (n x columns x resamples): bounds the memory.
_BATCH_ELEMENTS = 4_000_000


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


def bootstrap_ci(
    samples: np.ndarray,
    axis: int = 0,
    confidence: float = 0.95,
    method: str = "BCa",
    n_resamples: int = N_RESAMPLES,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and bootstrap confidence interval of the mean along `axis`.

    One vectorised `scipy.stats.bootstrap` call covers every other position (e.g. the grid
    points of a curve: samples of shape (seeds, points), axis 0). The resampling is seeded by
    `seed`, so the same data give the same interval. `method` is SciPy's: "BCa"
    (bias-corrected and accelerated, the default), "percentile" or "basic".

    Special cases, per position:

    - fewer than two values along `axis`: the mean (NaN with none), with NaN bounds (one value
      has no interval);
    - all values equal: both bounds are that value (every resample has that mean; BCa itself
      would be undefined here);
    - any NaN among the values: NaN mean and bounds.

    Returns (mean, low, high), each of the shape of `samples` without `axis` (0-d arrays for
    1-d samples).
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be between 0 and 1, got {confidence}")
    data = np.moveaxis(np.asarray(samples, dtype=np.float64), axis, 0)
    n = data.shape[0]
    shape = data.shape[1:]
    flat = data.reshape(n, int(np.prod(shape, dtype=np.int64)))
    mean = flat.mean(axis=0) if n else np.full(flat.shape[1], np.nan)
    low = np.full_like(mean, np.nan)
    high = np.full_like(mean, np.nan)
    if n >= 2:
        finite = ~np.isnan(flat).any(axis=0)
        constant = finite & (flat.max(axis=0) == flat.min(axis=0))
        low[constant] = high[constant] = mean[constant]
        spread = finite & ~constant
        if spread.any():
            # C order: SciPy's resamples depend on the memory layout, the interval must not.
            low[spread], high[spread] = _scipy_interval(
                np.ascontiguousarray(flat[:, spread]), confidence, method, n_resamples, seed)
    return mean.reshape(shape), low.reshape(shape), high.reshape(shape)


def _scipy_interval(data: np.ndarray, confidence: float, method: str, n_resamples: int,
                    seed: int) -> tuple[np.ndarray, np.ndarray]:
    """`scipy.stats.bootstrap` of the mean over axis 0 of (n, columns) data, none constant."""
    n, columns = data.shape
    batch = max(1, _BATCH_ELEMENTS // (n * columns))
    rng = np.random.default_rng(seed)
    with warnings.catch_warnings():
        # BCa warns (and gives NaN) for a degenerate bootstrap distribution; constant columns
        # never get here, and any NaN left is replaced below.
        warnings.simplefilter("ignore", stats.DegenerateDataWarning)
        warnings.simplefilter("ignore", RuntimeWarning)
        result = stats.bootstrap((data,), np.mean, n_resamples=n_resamples, batch=batch,
                                 vectorized=True, axis=0, confidence_level=confidence,
                                 method=method, rng=rng)
    low = np.asarray(result.confidence_interval.low, dtype=np.float64).reshape(columns)
    high = np.asarray(result.confidence_interval.high, dtype=np.float64).reshape(columns)
    undefined = np.isnan(low) | np.isnan(high)
    if undefined.any():
        # Near-constant data can still leave BCa undefined: the percentile interval of the
        # same bootstrap distribution stands in there.
        dist = result.bootstrap_distribution.reshape(columns, -1)[undefined]
        alpha = (1.0 - confidence) / 2.0
        low[undefined], high[undefined] = np.quantile(dist, [alpha, 1.0 - alpha], axis=1)
    return low, high
