"""Held-out representation diagnostics for logged robot data (Appendix E.4, Table E.4).

A frozen policy's average-pooled tokens are read out with ridge regression on held-out episodes,
with cross-validation grouped by episode (no episode contributes rows to both the fit and the
evaluation), targets taken `horizon` steps in the future (0.8 s at 30 Hz = 24 steps) or at the
present as a control, per-token-stream comparisons on the same rows and folds (camera tokens versus
language tokens), and 95% bootstrap intervals that resample episodes.

The ridge is the project's one closed-form ridge, `predroute.diagnostics.probes.ridge_fit` (torch,
float64, unpenalised intercept, dual form when samples < features); it is reused here rather than
copied. R^2 follows the same convention as the frozen-feature probes: pooled over outputs and
relative to the mean of the rows each fold was fitted on.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from predroute.diagnostics.probes import ridge_fit, ridge_predict
from predroute.errors import UserError
from predroute.stats.bootstrap import Interval, resample_indices

Metric = Literal["r2", "error"]


def seconds_to_steps(seconds: float, fps: float) -> int:
    """Horizon in steps: 0.8 s at 30 Hz -> 24."""
    if seconds < 0 or fps <= 0:
        raise UserError(f"seconds, fps: expected seconds >= 0 and fps > 0, got {seconds}, {fps}")
    return int(round(seconds * fps))


def pool_tokens(tokens) -> np.ndarray:
    """(n, L, D) token stream -> (n, D) average-pooled; (n, D) passes through."""
    arr = np.asarray(tokens, dtype=np.float64)
    if arr.ndim == 3:
        return arr.mean(axis=1)
    if arr.ndim != 2:
        raise UserError(f"tokens: expected (n, L, D) or (n, D), got shape {arr.shape}")
    return arr


def future_pairs(
    features: Sequence,  # per episode (T_i, D) or (T_i, L, D)
    targets: Sequence,  # per episode (T_i, K) or (T_i,)
    horizon: int,
    mode: Literal["value", "change"] = "value",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Readout rows: features at t, target at t + horizon ("value") or its change since t ("change").

    horizon = 0 with mode "value" is the present-state control. Returns X (n, D), Y (n, K),
    groups (n,) the episode index of every row, and t (n,).
    """
    if len(features) != len(targets) or len(features) == 0:
        raise UserError(f"features, targets: expected the same non-zero number of episodes, got {len(features)} and {len(targets)}")
    if horizon < 0:
        raise UserError(f"horizon: expected >= 0 steps, got {horizon}")
    if mode not in ("value", "change"):
        raise UserError(f"mode: expected 'value' or 'change', got {mode!r}")
    xs, ys, gs, ts = [], [], [], []
    for e, (f, y) in enumerate(zip(features, targets, strict=True)):
        f = pool_tokens(f)
        y = np.asarray(y, dtype=np.float64)
        y = y[:, None] if y.ndim == 1 else y
        if f.shape[0] != y.shape[0]:
            raise UserError(f"targets[{e}]: expected {f.shape[0]} frames like features[{e}], got {y.shape[0]}")
        n = f.shape[0] - horizon
        if n <= 0:
            continue  # episode shorter than the horizon contributes no rows
        ys.append(y[horizon:] - (y[:n] if mode == "change" else 0.0))
        xs.append(f[:n])
        gs.append(np.full(n, e))
        ts.append(np.arange(n))
    if not xs:
        raise UserError(f"horizon: {horizon} steps is longer than every episode")
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(gs), np.concatenate(ts)


def episode_folds(groups, n_folds: int = 5, seed: int = 0, strata=None) -> np.ndarray:
    """(n,) fold id of every row; whole episodes go to one fold, dealt round-robin after a seeded
    shuffle, within each stratum (e.g. task) when `strata` (n,) is given."""
    groups = np.asarray(groups).reshape(-1)
    episodes = np.unique(groups)
    if not 2 <= n_folds <= len(episodes):
        raise UserError(f"n_folds: expected 2..{len(episodes)} (the number of episodes), got {n_folds}")
    if strata is None:
        stratum = {g: 0 for g in episodes}
    else:
        strata = np.asarray(strata).reshape(-1)
        if strata.shape != groups.shape:
            raise UserError(f"strata: expected one entry per row ({groups.size}), got {strata.size}")
        stratum = {g: strata[np.flatnonzero(groups == g)[0]] for g in episodes}
    rng = np.random.default_rng(seed)
    fold_of, offset = {}, 0
    for s in sorted(set(stratum.values()), key=str):
        members = rng.permutation([g for g in episodes if stratum[g] == s])
        for i, g in enumerate(members):
            fold_of[g] = (offset + i) % n_folds
        offset += len(members)  # continue the deal so small strata do not all land in fold 0
    return np.array([fold_of[g] for g in groups])


@dataclass(frozen=True)
class CVPredictions:
    """Out-of-fold ridge predictions on every row, with the fitting folds' mean as the R^2 baseline."""

    y_true: np.ndarray  # (n, K)
    y_pred: np.ndarray  # (n, K) prediction of the fold that held the row out
    baseline: np.ndarray  # (n, K) mean target of the rows that fold was fitted on
    groups: np.ndarray  # (n,) episode of every row


def grouped_cv_predictions(X, Y, groups, alpha: float = 1.0, n_folds: int = 5, seed: int = 0,
                           strata=None) -> CVPredictions:
    """Episode-grouped cross-validated ridge readout (Appendix E.4). X (n, D), Y (n, K) or (n,)."""
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    Y = Y[:, None] if Y.ndim == 1 else Y
    groups = np.asarray(groups).reshape(-1)
    if X.ndim != 2 or X.shape[0] != Y.shape[0] or groups.shape[0] != X.shape[0]:
        raise UserError(f"X, Y, groups: expected (n, D), (n, K), (n,), got {X.shape}, {Y.shape}, {groups.shape}")
    if alpha <= 0:
        raise UserError(f"alpha: expected a ridge strength > 0, got {alpha}")
    folds = episode_folds(groups, n_folds, seed, strata)
    pred, base = np.empty_like(Y), np.empty_like(Y)
    for k in range(n_folds):
        test = folds == k
        W, b = ridge_fit(X[~test], Y[~test], alpha)
        pred[test] = ridge_predict(X[test], W, b).numpy()
        base[test] = Y[~test].mean(axis=0)
    return CVPredictions(Y, pred, base, groups)


def readout_score(cv: CVPredictions, rows: np.ndarray | None = None, metric: Metric = "r2") -> float:
    """R^2 pooled over outputs relative to the fitting folds' mean, or the mean Euclidean error per
    row ("error", e.g. position error in the target's units) on the given rows (default all)."""
    rows = np.arange(len(cv.y_true)) if rows is None else rows
    err = cv.y_true[rows] - cv.y_pred[rows]
    if metric == "error":
        return float(np.linalg.norm(err, axis=1).mean())
    if metric != "r2":
        raise UserError(f"metric: expected 'r2' or 'error', got {metric!r}")
    sst = float(((cv.y_true[rows] - cv.baseline[rows]) ** 2).sum())
    return float("nan") if sst == 0 else 1.0 - float((err**2).sum()) / sst


def _episode_resamples(groups: np.ndarray, n_boot: int, seed: int):
    members = [np.flatnonzero(groups == g) for g in np.unique(groups)]
    for draw in resample_indices(len(members), n_boot, seed):
        yield np.concatenate([members[i] for i in draw])


def readout_interval(cv: CVPredictions, metric: Metric = "r2", n_boot: int = 2000, alpha: float = 0.05,
                     seed: int = 0) -> Interval:
    """Readout score with a percentile interval resampling episodes."""
    boots = [readout_score(cv, rows, metric) for rows in _episode_resamples(cv.groups, n_boot, seed)]
    lo, hi = np.nanquantile(boots, [alpha / 2, 1 - alpha / 2])
    return Interval(readout_score(cv, None, metric), float(lo), float(hi))


def readout_gap(cv_a: CVPredictions, cv_b: CVPredictions, metric: Metric = "r2", n_boot: int = 2000,
                alpha: float = 0.05, seed: int = 0) -> Interval:
    """score(a) - score(b) on the same rows, with a paired interval (both see the same resampled
    episodes), e.g. the vision-minus-baseline gap in camera tokens (Appendix E.4)."""
    if not (np.array_equal(cv_a.groups, cv_b.groups) and np.array_equal(cv_a.y_true, cv_b.y_true)):
        raise UserError("cv_a, cv_b: a paired gap needs readouts of the same rows and targets")
    boots = [readout_score(cv_a, r, metric) - readout_score(cv_b, r, metric)
             for r in _episode_resamples(cv_a.groups, n_boot, seed)]
    lo, hi = np.nanquantile(boots, [alpha / 2, 1 - alpha / 2])
    return Interval(readout_score(cv_a, None, metric) - readout_score(cv_b, None, metric), float(lo), float(hi))


def compare_streams(streams: Mapping[str, np.ndarray], Y, groups, alpha: float = 1.0, n_folds: int = 5,
                    metric: Metric = "r2", reference: str | None = None, n_boot: int = 2000,
                    seed: int = 0, strata=None) -> dict[str, dict]:
    """Read the same target from several token streams (or policies) on the same rows and folds.

    streams: name -> (n, D) or (n, L, D) features (3-D streams are average-pooled).
    Returns name -> {"score", "low", "high"} and, with a `reference` stream, "gap_low"/"gap" /
    "gap_high" for score(name) - score(reference) with a paired episode bootstrap.
    """
    if reference is not None and reference not in streams:
        raise UserError(f"reference: {reference!r} is not one of the streams {list(streams)}")
    cvs = {name: grouped_cv_predictions(pool_tokens(X), Y, groups, alpha, n_folds, seed, strata)
           for name, X in streams.items()}
    out = {}
    for name, cv in cvs.items():
        ci = readout_interval(cv, metric, n_boot, seed=seed)
        out[name] = {"score": ci.estimate, "low": ci.low, "high": ci.high}
        if reference is not None and name != reference:
            gap = readout_gap(cv, cvs[reference], metric, n_boot, seed=seed)
            out[name].update(gap=gap.estimate, gap_low=gap.low, gap_high=gap.high)
    return out
