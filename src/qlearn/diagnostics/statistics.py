"""Aggregate statistics over seeds: interquartile mean and percentile-bootstrap intervals
(Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice")."""

from __future__ import annotations

import numpy as np


def iqm(values) -> float:
    """Interquartile mean: the mean after dropping floor(n/4) values from each end.

    Args:
      values: [n] numbers (NaN not allowed).
    Returns:
      the trimmed mean (the plain mean for n < 4).
    """
    x = np.sort(np.asarray(values, dtype=float))
    if x.size == 0:
        return float("nan")
    cut = x.size // 4
    return float(np.mean(x[cut:x.size - cut]))


def bootstrap_interval(values, statistic=iqm, confidence: float = 0.95,
                       num_resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap interval of ``statistic`` over resamples of the seeds.

    Args:
      values: [n] one number per seed.
      statistic: function of a [n] array.
      confidence: interval mass, e.g. 0.95.
      num_resamples: bootstrap resamples (with replacement, of size n).
      seed: NumPy seed, so the interval is reproducible.
    Returns:
      (low, high).
    """
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    samples = x[rng.integers(0, x.size, size=(num_resamples, x.size))]
    stats = np.array([statistic(s) for s in samples])
    alpha = (1.0 - confidence) / 2.0
    return float(np.quantile(stats, alpha)), float(np.quantile(stats, 1.0 - alpha))
