"""The one bootstrap of the reports: percentile intervals of a mean and of differences of means.

Every interval is the percentile bootstrap at ``level`` over ``draws`` resamples of episodes with
replacement, from a fixed seed (a report is reproducible):

- :func:`mean_ci`: the mean of one cell's returns;
- :func:`paired_difference_ci`: ``mean_k (a_k - b_k)`` of two cells over the same reset seeds
  (the pairs resampled together: the paired comparison every verdict of the attack suite uses);
- :func:`mean_difference_ci`: ``mean(a) - mean(b)`` of two cells resampled independently (for
  cells whose episodes are not paired);
- :func:`recovered_share_ci`: the share of a baseline's gap a hardened team recovers,
  ``(mean(w_h) - mean(w_b)) / (mean(c_b) - mean(w_b))``, three cells over the same reset seeds
  resampled together;
- :func:`lowest_mean_odds`: for cells over the same reset seeds, the share of resamples (the
  episodes of every cell resampled together) in which each cell has the lowest mean: how far a
  "lowest mean" verdict is decided by the sample of reset seeds.

At 16 episodes the percentile bootstrap runs somewhat narrow; an interval that holds 0 is the
stronger statement (the difference is not resolved).
"""

from __future__ import annotations

import numpy as np

__all__ = ["lowest_mean_odds", "mean_ci", "mean_difference_ci", "paired_difference_ci", "recovered_share_ci"]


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


def recovered_share_ci(clean_b: list[float], worst_b: list[float], worst_h: list[float], level: float = 0.95,
                       draws: int = 4000, seed: int = 0) -> tuple[float, float, float]:  # fmt: skip
    """``r = (mean(w_h) - mean(w_b)) / (mean(c_b) - mean(w_b))`` and its ``level`` interval: the share
    of the baseline's gap between its clean return ``c_b`` and its worst attacked return ``w_b`` that
    the hardened team's worst attacked return ``w_h`` recovers (1: the attack costs it nothing
    against the baseline's clean return; 0: no better than the baseline), the episodes of the three
    cells (the same reset seeds) resampled together. NaN where the baseline has no gap."""
    c, wb, wh = (np.asarray(v, dtype=np.float64) for v in (clean_b, worst_b, worst_h))
    if not (c.shape == wb.shape == wh.shape):
        raise ValueError(f"paired cells need the same episodes, got {c.size}, {wb.size} and {wh.size}")
    gap = c.mean() - wb.mean()
    if gap <= 0:
        return float("nan"), float("nan"), float("nan")
    idx = np.random.default_rng(seed).integers(0, c.size, (draws, c.size))
    gaps = c[idx].mean(1) - wb[idx].mean(1)
    shares = np.where(gaps > 0, (wh[idx].mean(1) - wb[idx].mean(1)) / np.where(gaps > 0, gaps, 1.0), np.nan)
    lo, hi = np.nanquantile(shares, [(1 - level) / 2, (1 + level) / 2])
    return float((wh.mean() - wb.mean()) / gap), float(lo), float(hi)


def lowest_mean_odds(cells: dict[str, list[float]], draws: int = 4000, seed: int = 0) -> dict[str, float]:
    """``P_bootstrap(mean(R_a) = min_b mean(R_b))`` for each cell ``a`` of ``cells`` (name -> returns over
    the same reset seeds): the share of ``draws`` resamples of the episodes, drawn together for every
    cell (the pairing kept), in which ``a``'s mean is the lowest, a tie shared equally among the tied
    cells. The shares sum to 1; over many verdicts their sum is the expected count of lowest means
    under resampling the reset seeds, against which an observed count can be read."""
    names = list(cells)
    sizes = [np.size(cells[k]) for k in names]
    if len(set(sizes)) != 1:
        raise ValueError(f"paired cells need the same episodes, got {sizes}")
    r = np.stack([np.asarray(cells[k], dtype=np.float64).reshape(-1) for k in names])  # (F, E)
    idx = np.random.default_rng(seed).integers(0, r.shape[1], (draws, r.shape[1]))
    means = r[:, idx].mean(-1)  # (F, draws)
    low = means == means.min(0, keepdims=True)
    share = (low / low.sum(0, keepdims=True)).mean(1)
    return {k: float(v) for k, v in zip(names, share)}
