"""Exact paired sign test (Appendix E.2) and Pearson correlation with a Fisher-z interval (Section 6,
Appendix D.4: "displacement readout is associated with position-shift success (r = 0.82)")."""

from __future__ import annotations

import math
from statistics import NormalDist
from typing import NamedTuple

import numpy as np

from predroute.errors import UserError


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact paired sign test over discordant blocks (Appendix E.2).

    Ties are dropped before calling. Under H0 each of the n = wins + losses discordant blocks is a
    win with probability 1/2, so p = min(1, 2 * P[Binom(n, 1/2) <= min(wins, losses)]).
    Table E.3 text: 11 wins, 0 losses -> p = 0.001; 11 wins, 2 losses -> p = 0.022.
    """
    for name, v in (("wins", wins), ("losses", losses)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise UserError(f"{name}: expected a non-negative integer count of blocks, got {v!r}")
    n = int(wins) + int(losses)
    if n == 0:
        return 1.0
    k = min(int(wins), int(losses))
    tail = sum(math.comb(n, i) for i in range(k + 1))
    # exact rational arithmetic up to the final division, so p is exact for any n
    return min(1.0, 2 * tail / 2**n)


class Correlation(NamedTuple):
    """Pearson r with a (1 - alpha) Fisher-z interval over n pairs."""

    r: float
    low: float
    high: float
    n: int


def pearson_r(x, y, alpha: float = 0.05) -> Correlation:
    """Pearson correlation with the Fisher z-transform interval tanh(atanh(r) +- z_{1-alpha/2}/sqrt(n-3)).

    Fisher z (not a bootstrap) because the paper's correlation is over only 12 checkpoints, where
    resampling pairs is unstable; it needs n >= 4. |r| = 1 gives the degenerate interval [r, r].
    """
    xa = np.asarray(x, dtype=np.float64).reshape(-1)
    ya = np.asarray(y, dtype=np.float64).reshape(-1)
    if xa.shape != ya.shape:
        raise UserError(f"x, y: expected the same number of values, got {xa.size} and {ya.size}")
    if xa.size < 4:
        raise UserError(f"x: expected at least 4 pairs for a Fisher-z interval, got {xa.size}")
    if not (np.all(np.isfinite(xa)) and np.all(np.isfinite(ya))):
        raise UserError("x, y: expected finite numbers (NaN or inf found)")
    if not 0.0 < alpha < 1.0:
        raise UserError(f"alpha: expected a level in (0, 1), got {alpha!r}")
    xc, yc = xa - xa.mean(), ya - ya.mean()
    denom = math.sqrt(float(xc @ xc) * float(yc @ yc))
    if denom == 0.0:
        raise UserError("x, y: a constant input has no correlation")
    r = max(-1.0, min(1.0, float(xc @ yc) / denom))
    if abs(r) == 1.0:
        return Correlation(r, r, r, int(xa.size))
    half = NormalDist().inv_cdf(1 - alpha / 2) / math.sqrt(xa.size - 3)
    z = math.atanh(r)
    return Correlation(r, math.tanh(z - half), math.tanh(z + half), int(xa.size))
