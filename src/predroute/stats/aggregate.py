"""Aggregation of simulated evaluation results into the Table 1 columns (Appendix D.2).

Per-suite success rates (percent) are averaged over suites for every condition; the PRO mean
averages the perturbation conditions; retention is computed *within each suite* as the mean
perturbed success divided by the unperturbed success, and only then averaged across suites
(Appendix D.2: "Retention is computed within each suite as perturbed success divided by unperturbed
success and then averaged across suites"). Retention is a fraction (0.635 in Table 1), not a percent.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from predroute.errors import UserError

# Condition names as `predroute eval policy` writes them; `none` is the unperturbed LIBERO condition.
UNPERTURBED = "none"
PERTURBATIONS = ("language", "position", "object", "task", "environment")
OPTIONAL_PERTURBATIONS = ("blur",)


def _check_percent(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise UserError(f"per_suite{where}: expected a success percentage (number), got {value!r}")
    value = float(value)
    if not math.isfinite(value) or not 0.0 <= value <= 100.0:
        raise UserError(f"per_suite{where}: expected a success percentage in [0, 100], got {value}")
    return value


def _conditions(per_suite: Mapping[str, Mapping[str, float]], families: Sequence[str] | None = None) -> list[str]:
    """The perturbation conditions every suite must carry: `families` (default the five LIBERO-PRO
    families) plus any optional one (blur) that the first suite has."""
    if not isinstance(per_suite, Mapping) or not per_suite:
        raise UserError("per_suite: expected a non-empty dict suite -> condition -> success %")
    first = next(iter(per_suite.values()))
    if not isinstance(first, Mapping):
        raise UserError("per_suite: expected a dict suite -> condition -> success %")
    families = list(PERTURBATIONS if families is None else families)
    unknown = [c for c in families if c not in PERTURBATIONS]
    if unknown or not families:
        raise UserError(f"families {families}: expected a non-empty subset of {list(PERTURBATIONS)}")
    return families + [c for c in OPTIONAL_PERTURBATIONS if c in first and c not in families]


def aggregate_suites(per_suite: Mapping[str, Mapping[str, float]],
                     families: Sequence[str] | None = None) -> dict[str, float]:
    """Table 1 columns from per-suite success rates (Appendix D.2, Tables 1 and D.2).

    per_suite: {suite: {condition: success %}} with conditions `none`, `language`, `position`,
      `object`, `task`, `environment` and optionally `blur` (then in every suite).
    families: the perturbation families to aggregate (default all five); a backend that lacks one
      (real LIBERO-PRO has no environment suites) aggregates the ones it has, and says so.
    Returns {condition: mean % over suites, ..., "pro_mean": mean % over the perturbation
      conditions, "retention": per-suite (mean perturbed / unperturbed) averaged over suites}.
    """
    perturbed = _conditions(per_suite, families)
    wanted = [UNPERTURBED, *perturbed]
    table = {}
    for suite, cells in per_suite.items():
        if not isinstance(cells, Mapping):
            raise UserError(f"per_suite[{suite!r}]: expected a dict condition -> success %")
        missing = [c for c in wanted if c not in cells]
        if missing:
            raise UserError(f"per_suite[{suite!r}]: missing condition(s) {missing}; expected {wanted}")
        extra = [c for c in cells if c not in wanted]
        if extra:
            raise UserError(f"per_suite[{suite!r}]: unknown condition(s) {extra}; expected {wanted}")
        table[suite] = {c: _check_percent(cells[c], f"[{suite!r}][{c!r}]") for c in wanted}
    out = {c: float(np.mean([table[s][c] for s in table])) for c in wanted}
    out["pro_mean"] = float(np.mean([out[c] for c in perturbed]))
    ratios = []
    for suite, cells in table.items():
        if cells[UNPERTURBED] <= 0.0:
            raise UserError(f"per_suite[{suite!r}]['none']: unperturbed success is 0, retention is undefined")
        ratios.append(np.mean([cells[c] for c in perturbed]) / cells[UNPERTURBED])
    out["retention"] = float(np.mean(ratios))
    return out


def seed_summary(values: Sequence[float], ddof: int = 1) -> tuple[float, float]:
    """Mean and standard deviation over training seeds (Table 1: "mean +- standard deviation over
    three seeds").

    The paper does not say which estimator it uses; the default is the sample standard deviation
    (ddof=1, the usual convention for a handful of seeds). ddof=0 gives the population form.
    A single seed returns std = 0.0 for ddof=0 and NaN for ddof=1.
    """
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.size == 0:
        raise UserError("values: expected at least one per-seed value, got none")
    if not np.all(np.isfinite(arr)):
        raise UserError(f"values: expected finite numbers, got {arr.tolist()}")
    if ddof not in (0, 1):
        raise UserError(f"ddof: expected 0 or 1, got {ddof}")
    std = float(np.std(arr, ddof=ddof)) if arr.size > ddof else float("nan")
    return float(arr.mean()), std


def seed_cell(values) -> dict:
    """One table cell over seeds: {"mean", "std", "seeds"} of the finite values (`seed_summary`,
    ddof=1); std None for a single seed, mean None when no seed has a value; "seeds" keeps every
    seed's value (None where missing), so a reader can see which seed is absent."""
    seeds = [None if v is None or not np.isfinite(v) else float(v) for v in values]
    finite = [v for v in seeds if v is not None]
    if not finite:
        return {"mean": None, "std": None, "seeds": seeds}
    mean, std = seed_summary(finite)
    return {"mean": mean, "std": std if len(finite) > 1 else None, "seeds": seeds}


def format_cell(cell: dict | None, scale: float = 1.0, digits: int = 3, missing: str = "--") -> str:
    """'mean ± std' of a `seed_cell` (× scale); the std left out when undefined (one seed)."""
    mean = None if cell is None else cell.get("mean")
    if mean is None or not np.isfinite(mean):
        return missing
    text = f"{mean * scale:.{digits}f}"
    std = cell.get("std")
    return text if std is None or not np.isfinite(std) else f"{text} ± {std * scale:.{digits}f}"
