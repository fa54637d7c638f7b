"""Percentile bootstrap intervals: over staged blocks (real-robot success, Appendix E.2, Table E.3)
and over episodes (held-out representation readouts, Appendix E.4).

Both resample whole units (a block, an episode) with replacement, so that trials within a block, or
frames within an episode, never count as independent evidence.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from predroute.errors import UserError


class Interval(NamedTuple):
    """A point estimate with a (1 - alpha) percentile interval; unpacks as (estimate, low, high)."""

    estimate: float
    low: float
    high: float


def _check_common(n_boot: int, alpha: float) -> None:
    if not isinstance(n_boot, (int, np.integer)) or n_boot < 1:
        raise UserError(f"n_boot: expected a positive integer, got {n_boot!r}")
    if not 0.0 < alpha < 1.0:
        raise UserError(f"alpha: expected a level in (0, 1), got {alpha!r}")


def _as_scores(x, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim not in (1, 2) or arr.shape[0] == 0:
        raise UserError(f"{name}: expected a non-empty (n,) or (n, k) array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise UserError(f"{name}: expected finite numbers (NaN or inf found)")
    return arr


def resample_indices(n: int, n_boot: int, seed: int) -> np.ndarray:
    """(n_boot, n) int64 unit indices drawn with replacement, fixed by `seed`."""
    return np.random.default_rng(seed).integers(0, n, size=(n_boot, n))


def block_bootstrap_ci(block_scores, n_boot: int = 10000, alpha: float = 0.05, seed: int = 0):
    """Percentile interval of the mean block score, resampling blocks (Appendix E.2, Table E.3).

    block_scores: (n_blocks,) one score per block (e.g. mean success over its trials), or
      (n_blocks, k) for k policies on the same blocks: every policy then sees the same resampled
      blocks (a paired bootstrap), and a list of k Intervals is returned.
    Returns Interval(mean, low, high) in the units of the scores.
    """
    _check_common(n_boot, alpha)
    scores = _as_scores(block_scores, "block_scores")
    idx = resample_indices(scores.shape[0], n_boot, seed)
    boots = scores[idx].mean(axis=1)  # (n_boot,) or (n_boot, k)
    lo, hi = np.quantile(boots, [alpha / 2, 1 - alpha / 2], axis=0)
    est = scores.mean(axis=0)
    if scores.ndim == 1:
        return Interval(float(est), float(lo), float(hi))
    return [Interval(float(e), float(a), float(b)) for e, a, b in zip(est, lo, hi, strict=True)]


def bootstrap_ci(
    values,
    groups=None,
    statistic: Callable[[np.ndarray], float] | None = None,
    n_boot: int = 10000,
    alpha: float = 0.05,
    seed: int = 0,
) -> Interval:
    """Percentile interval resampling episodes (Appendix E.4: "95% bootstrap intervals over episodes").

    values: (n,) or (n, k) per-sample values. Without `groups` each row is one episode.
    groups: (n,) episode id of every row; whole episodes are resampled and their rows pooled.
    statistic: maps the pooled rows (m,) or (m, k) to a float; default the mean of a 1-D array.
    """
    _check_common(n_boot, alpha)
    vals = _as_scores(values, "values")
    default_mean = statistic is None
    if default_mean:
        if vals.ndim != 1:
            raise UserError("statistic: required when values is 2-D (the default is the mean of 1-D values)")
        statistic = np.mean
    if groups is None:
        groups = np.arange(vals.shape[0])
    groups = np.asarray(groups).reshape(-1)
    if groups.shape[0] != vals.shape[0]:
        raise UserError(f"groups: expected {vals.shape[0]} entries (one per row of values), got {groups.shape[0]}")
    labels, inverse = np.unique(groups, return_inverse=True)
    idx = resample_indices(len(labels), n_boot, seed)
    if default_mean:
        # the pooled mean of resampled episodes is sum of their sums over sum of their sizes
        sums = np.bincount(inverse, weights=vals, minlength=len(labels))
        sizes = np.bincount(inverse, minlength=len(labels)).astype(np.float64)
        boots = sums[idx].sum(axis=1) / sizes[idx].sum(axis=1)
    else:
        members = [np.flatnonzero(inverse == i) for i in range(len(labels))]
        boots = np.array([statistic(vals[np.concatenate([members[i] for i in draw])]) for draw in idx])
    lo, hi = np.quantile(boots, [alpha / 2, 1 - alpha / 2])
    return Interval(float(statistic(vals)), float(lo), float(hi))
