"""Table 1, Table D.1 and the summary figure of a closed-loop evaluation, with 95% episode-bootstrap
intervals (Section 6 Table 1; Appendix D.2 Table D.1).

Cells are success percentages over a cell's episodes. Table 1's columns are `aggregate_suites` of the
per-cell successes (suite means per condition, the PRO mean, retention within each suite averaged over
suites). Its intervals resample paired episode units, a (task, trial) with its records under every
condition, within each suite: a resample keeps each episode's pairing across conditions (retention is
a paired ratio) and the design's episodes per suite (resampling units across suites would leave some
suites with a handful of episodes, where retention is often undefined). Table D.1's cells resample
that cell's episodes (`bootstrap_ci`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from predroute.errors import UserError
from predroute.stats import PERTURBATIONS, UNPERTURBED, Interval, aggregate_suites, bootstrap_ci
from predroute.stats.aggregate import OPTIONAL_PERTURBATIONS
from predroute.stats.bootstrap import resample_indices

N_BOOT = 2000  # bootstrap resamples per interval
SUITE_LABELS = {"spatial": "Spatial", "object": "Object", "goal": "Goal", "long": "LIBERO-10"}
SUITE_ORDER = ("spatial", "object", "goal", "long")  # Table D.1's row order
T1_LABELS = {"none": "LIBERO mean", "language": "Lang.", "position": "Position", "object": "Object",
             "task": "Task", "environment": "Env.", "blur": "Blur", "pro_mean": "PRO mean", "retention": "Ret."}
D1_LABELS = {"none": "none", "language": "lang.", "position": "pos.", "object": "obj.", "task": "task",
             "environment": "env.", "blur": "blur"}


def condition_order(conditions: Sequence[str]) -> list[str]:
    """Table 1's column order (none, then the PRO families, then the optional ones), other conditions after."""
    order = (UNPERTURBED, *PERTURBATIONS, *OPTIONAL_PERTURBATIONS)
    return sorted(conditions, key=lambda c: (order.index(c) if c in order else len(order), c))


def suite_order(suites: Sequence[str]) -> list[str]:
    """The paper's row order (Spatial, Object, Goal, LIBERO-10), other suites after."""
    return sorted(suites, key=lambda s: (SUITE_ORDER.index(s) if s in SUITE_ORDER else len(SUITE_ORDER), s))


def cell_success(records: Sequence[dict]) -> dict[str, dict[str, float]]:
    """{suite: {condition: success %}} over the records of each cell."""
    cells: dict[str, dict[str, list]] = {}
    for r in records:
        cells.setdefault(r["suite"], {}).setdefault(r["condition"], []).append(bool(r["success"]))
    return {s: {c: 100.0 * float(np.mean(v)) for c, v in conds.items()} for s, conds in cells.items()}


def table1_conditions(records: Sequence[dict], families: Sequence[str] = PERTURBATIONS) -> list[str] | None:
    """Table 1's conditions if every suite has none and the families (default the five; plus blur if
    every suite has it)."""
    have: dict[str, set] = {}
    for r in records:
        have.setdefault(r["suite"], set()).add(r["condition"])
    if not have:
        return None
    wanted = [UNPERTURBED, *families]
    wanted += [c for c in OPTIONAL_PERTURBATIONS if c not in wanted and all(c in h for h in have.values())]
    return wanted if all(set(wanted) <= h for h in have.values()) else None


def table1_columns(records: Sequence[dict], n_boot: int = N_BOOT, seed: int = 0,
                   families: Sequence[str] = PERTURBATIONS) -> dict[str, Interval] | None:
    """{column: Interval(estimate, low, high)} of Table 1 (percent; retention a fraction), or None when
    the records lack Table 1's conditions. The estimate is `aggregate_suites` of the per-cell
    successes; the interval is the percentile interval of the same over paired, suite-stratified
    resamples (module docstring), NaN where some resample leaves it undefined (retention of a suite
    whose resampled unperturbed success is 0). families: the perturbation families aggregated (a backend
    without some family, like real LIBERO-PRO without environment, passes the ones it has)."""
    conds = table1_conditions(records, families)
    if conds is None:
        return None
    suites = sorted({r["suite"] for r in records})
    draws = []  # per suite: (n_boot, C) success % of the resampled units
    for i, suite in enumerate(suites):
        matrix = _unit_matrix([r for r in records if r["suite"] == suite], conds)
        draws.append(100.0 * _nanmean(matrix[resample_indices(len(matrix), n_boot, seed + i)], axis=1))
    draws = np.stack(draws, 1)  # (n_boot, S, C)
    fams = [c for c in conds if c != UNPERTURBED]
    point = _aggregate({s: {c: v for c, v in cells.items() if c in conds}
                        for s, cells in cell_success(records).items() if s in suites}, fams)
    boots = [_aggregate({s: dict(zip(conds, draw[k], strict=True)) for k, s in enumerate(suites)}, fams)
             for draw in draws]
    out = {}
    for column in [*conds, "pro_mean", "retention"]:
        values = np.array([b.get(column, np.nan) for b in boots])
        low, high = np.quantile(values, [0.025, 0.975]) if np.isfinite(values).all() else (np.nan, np.nan)
        out[column] = Interval(point.get(column, np.nan), float(low), float(high))
    return out


def _unit_matrix(records: Sequence[dict], conds: list[str]) -> np.ndarray:
    """(units, C) success (0/1; NaN where a unit lacks a condition) of paired (task, trial) units."""
    units = sorted({(int(r["task"]), int(r["trial"])) for r in records})
    row = {u: i for i, u in enumerate(units)}
    matrix = np.full((len(units), len(conds)), np.nan)
    for r in records:
        if r["condition"] in conds:
            matrix[row[int(r["task"]), int(r["trial"])], conds.index(r["condition"])] = float(r["success"])
    return matrix


def _nanmean(x: np.ndarray, axis: int) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.nansum(x, axis) / np.isfinite(x).sum(axis)


def _aggregate(per_suite: dict[str, dict[str, float]], families: Sequence[str]) -> dict[str, float]:
    """aggregate_suites of {suite: {condition: success %}}; {} if a cell is undefined (NaN); retention
    left out where a suite's unperturbed success is 0 (undefined)."""
    if not all(np.isfinite(v) for cells in per_suite.values() for v in cells.values()):
        return {}
    if min(cells[UNPERTURBED] for cells in per_suite.values()) > 0:
        return aggregate_suites(per_suite, families)
    safe = {s: {**cells, UNPERTURBED: 1.0} for s, cells in per_suite.items()}  # everything but retention
    out = aggregate_suites(safe, families)
    out[UNPERTURBED] = float(np.mean([cells[UNPERTURBED] for cells in per_suite.values()]))
    del out["retention"]
    return out


def cell_intervals(records: Sequence[dict], n_boot: int = N_BOOT, seed: int = 0) -> dict[str, dict[str, Interval]]:
    """{suite: {condition: Interval}} of success % per cell, resampling that cell's episodes."""
    cells: dict[str, dict[str, list]] = {}
    for r in records:
        cells.setdefault(r["suite"], {}).setdefault(r["condition"], []).append(100.0 * bool(r["success"]))
    return {s: {c: bootstrap_ci(np.array(v), n_boot=n_boot, seed=seed) for c, v in conds.items()}
            for s, conds in cells.items()}


def fmt(iv: Interval | None, digits: int = 1) -> str:
    """'estimate [low, high]'; 'n/a' where undefined."""
    if iv is None or not np.isfinite(iv.estimate):
        return "n/a"
    if not (np.isfinite(iv.low) and np.isfinite(iv.high)):
        return f"{iv.estimate:.{digits}f} [n/a]"
    return f"{iv.estimate:.{digits}f} [{iv.low:.{digits}f}, {iv.high:.{digits}f}]"


def table_1(name: str, columns: dict[str, Interval] | None, note: str,
            families: Sequence[str] = PERTURBATIONS) -> str:
    """Table 1's layout (Section 6): LIBERO mean, the PRO families, PRO mean, retention; one row.
    With fewer families than the paper's five, the note says which the PRO mean and retention average."""
    if columns is None:
        return (f"# Table 1 ({name})\n\nTable 1 needs the conditions none, {', '.join(families)} in every "
                "suite; this evaluation does not have them all (see table_d1.md).\n")
    missing = [c for c in PERTURBATIONS if c not in families]
    if missing:
        note = (f"PRO mean and retention average the families this backend has ({', '.join(families)}); the "
                f"paper's also average {', '.join(missing)}, which this backend does not offer, so they are not "
                f"the paper's five-family figures. " + note)
    keys = [k for k in columns if k != "retention"] + ["retention"]
    head = "| Variant | " + " | ".join(T1_LABELS.get(k, k) for k in keys) + " |"
    rule = "|---|" + "---:|" * len(keys)
    row = f"| {name} | " + " | ".join(fmt(columns[k], 3 if k == "retention" else 1) for k in keys) + " |"
    return f"# Table 1 ({name})\n\n{head}\n{rule}\n{row}\n\n{note}\n"


def table_d1(name: str, cells: dict[str, dict[str, Interval]], conditions: Sequence[str], note: str) -> str:
    """Table D.1's layout (Appendix D.2): one row per suite, one column per condition."""
    head = "| Variant / suite | " + " | ".join(D1_LABELS.get(c, c) for c in conditions) + " |"
    rule = "|---|" + "---:|" * len(conditions)
    lines = [head, rule, f"| *{name}* |" + " |" * len(conditions)]
    for s in suite_order(cells):
        lines.append(f"| {SUITE_LABELS.get(s, s)} | " + " | ".join(fmt(cells[s].get(c)) for c in conditions) + " |")
    return f"# Table D.1 ({name})\n\n" + "\n".join(lines) + f"\n\n{note}\n"


def plot_summary(name: str, cells: dict[str, dict[str, Interval]], conditions: Sequence[str], path) -> str:
    """summary.png: success per condition (groups) and suite (bars), 95% intervals as whiskers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from predroute.io import save_figure

    if not cells:
        raise UserError("records: no finished episodes to plot")
    suites = suite_order(cells)
    width = 0.8 / len(suites)
    fig, ax = plt.subplots(figsize=(1.2 + 1.1 * len(conditions), 3.4))
    for k, s in enumerate(suites):
        x = np.arange(len(conditions)) + (k - (len(suites) - 1) / 2) * width
        ivs = [cells[s].get(c) for c in conditions]
        est = np.array([np.nan if iv is None else iv.estimate for iv in ivs])
        lo = np.array([np.nan if iv is None else iv.estimate - iv.low for iv in ivs])
        hi = np.array([np.nan if iv is None else iv.high - iv.estimate for iv in ivs])
        ax.bar(x, est, width, yerr=[lo, hi], capsize=2, label=SUITE_LABELS.get(s, s))
    ax.set_xticks(np.arange(len(conditions)), [D1_LABELS.get(c, c) for c in conditions])
    ax.set_ylim(0, 118)  # room for the legend above the 100% bars
    ax.set_yticks(range(0, 101, 20))
    ax.set_ylabel("success (%)")
    ax.set_title(f"{name}: closed-loop success per condition and suite (95% bootstrap)")
    ax.legend(fontsize=7, ncol=len(suites), loc="upper center", frameon=False)
    fig.tight_layout()
    return save_figure(fig, path)


SEED_STD = ("none", "position", "pro_mean")  # Table 1's columns with "± std over seeds"; the rest are seed means


def seed_columns(per_seed: Sequence[dict | None]) -> dict[str, dict]:
    """{column: seed_cell} of Table 1 over training seeds, from each seed's results["table_1"]."""
    from predroute.stats.aggregate import seed_cell

    tables = [t for t in per_seed if t]
    if not tables:
        return {}
    return {k: seed_cell([t[k]["estimate"] for t in tables]) for k in tables[0]}


def seed_table_1(name: str, columns: dict[str, dict], seeds: int, note: str) -> str:
    """Table 1's layout over seeds (Section 6) for one variant (`seed_rows_1`)."""
    return seed_rows_1(f"{name}, {seeds} seeds", {name: columns}, note)


def seed_rows_1(title: str, rows: dict[str, dict[str, dict]], note: str) -> str:
    """Table 1's layout over seeds (Section 6), one row per variant name -> `seed_columns`: LIBERO,
    Position and PRO mean as mean ± std, the other columns seed means, retention a fraction."""
    from predroute.stats.aggregate import format_cell

    filled = [c for c in rows.values() if c]
    if not filled:
        return f"# Table 1 ({title})\n\nTable 1 needs the paper's six conditions in every suite.\n"
    keys = [k for k in filled[0] if k != "retention"] + ["retention"]
    lines = ["| Variant | " + " | ".join(T1_LABELS.get(k, k) for k in keys) + " |", "|---|" + "---:|" * len(keys)]
    for name, columns in rows.items():
        cells = [format_cell(columns.get(k) if k in SEED_STD else {**columns.get(k, {}), "std": None},
                             digits=3 if k == "retention" else 1, missing="n/a") for k in keys]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return f"# Table 1 ({title})\n\n" + "\n".join(lines) + f"\n\n{note}\n"


def seed_table_d1(name: str, per_seed: Sequence[dict], conditions: Sequence[str], note: str) -> str:
    """Table D.1's layout over seeds (Appendix D.2) for one variant (`seed_blocks_d1`)."""
    return seed_blocks_d1(f"{name}, {len(per_seed)} seeds", {name: per_seed}, conditions, note)


def seed_blocks_d1(title: str, blocks: dict[str, Sequence[dict]], conditions: Sequence[str], note: str) -> str:
    """Table D.1's layout over seeds (Appendix D.2), one block of suite rows per variant name -> its
    seeds' {suite: {condition: success %}}: each cell the mean over seeds of its success %."""
    head = "| Variant / suite | " + " | ".join(D1_LABELS.get(c, c) for c in conditions) + " |"
    lines = [head, "|---|" + "---:|" * len(conditions)]
    for name, per_seed in blocks.items():
        lines.append(f"| *{name}* |" + " |" * len(conditions))
        for s in suite_order(per_seed[0]):
            means = [np.mean([p[s][c] for p in per_seed]) if all(c in p.get(s, {}) for p in per_seed) else None
                     for c in conditions]
            lines.append(f"| {SUITE_LABELS.get(s, s)} | "
                         + " | ".join("n/a" if m is None else f"{m:.1f}" for m in means) + " |")
    return f"# Table D.1 ({title})\n\n" + "\n".join(lines) + f"\n\n{note}\n"
