"""The one bootstrap of the reports: percentile intervals of a mean and of differences of means.

Every interval is the percentile bootstrap at ``level`` over ``draws`` resamples of episodes with
replacement, from a fixed seed (a report is reproducible):

- :func:`mean_ci`: the mean of one cell's returns;
- :func:`paired_difference_ci`: ``mean_k (a_k - b_k)`` of two cells over the same reset seeds
  (the pairs resampled together: the paired comparison every verdict of the attack suite uses);
- :func:`mean_difference_ci`: ``mean(a) - mean(b)`` of two cells resampled independently (for
  cells whose episodes are not paired).

At 16 episodes the percentile bootstrap runs somewhat narrow; an interval that holds 0 is the
stronger statement (the difference is not resolved).
"""

from __future__ import annotations

import numpy as np

__all__ = ["mean_ci", "mean_difference_ci", "paired_difference_ci"]


def _interval(samples: np.ndarray, level: float) -> tuple[float, float]:
    lo, hi = np.quantile(samples, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def _resample(x: np.ndarray, rng: np.random.Generator, draws: int) -> np.ndarray:
    """``draws`` bootstrap means of ``x`` (indices drawn with replacement)."""
    return x[rng.integers(0, x.size, (draws, x.size))].mean(1)


def mean_ci(x: list[float], level: float = 0.95, draws: int = 4000, seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap ``level`` interval of the mean of ``x``."""
    return _interval(_resample(np.asarray(x, dtype=np.float64), np.random.default_rng(seed), draws), level)


def mean_difference_ci(a: list[float], b: list[float], level: float = 0.95, draws: int = 4000,
                       seed: int = 0) -> tuple[float, float, float]:  # fmt: skip
    """``mean(a) - mean(b)`` and its ``level`` interval, the episodes of each cell resampled on their own."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    rng = np.random.default_rng(seed)
    d = _resample(x, rng, draws) - _resample(y, rng, draws)
    return (float(x.mean() - y.mean()), *_interval(d, level))


def paired_difference_ci(a: list[float], b: list[float], level: float = 0.95, draws: int = 4000,
                         seed: int = 0) -> tuple[float, float, float]:  # fmt: skip
    """``mean(a_k - b_k)`` over paired episodes ``k`` (the same reset seeds in both cells) and its
    ``level`` interval (the pairs kept together)."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.shape != y.shape:
        raise ValueError(f"paired cells need the same episodes, got {x.size} and {y.size}")
    d = x - y
    return (float(d.mean()), *_interval(_resample(d, np.random.default_rng(seed), draws), level))
