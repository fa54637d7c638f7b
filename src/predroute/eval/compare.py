"""Paired comparison of closed-loop evaluations: the same episodes under two or more policies (issue 14).

Trial k of task t starts from the same episode seed in every evaluation made with the same `--seed` and
backend, so two policies' records pair up episode by episode. On the episodes both evaluations hold,
each row gives both successes, their difference with a 95% paired episode-bootstrap interval (one
resample of episodes, shared by both policies), the discordant episodes (won: only the other policy
succeeds; lost: only the reference does) and the exact two-sided sign test over them (McNemar's exact
test). Rows: every condition over all suites (episodes pooled, which equals the mean over suites when
every suite has the same number of episodes, as in the paper's design), then each suite. With --out,
compare.png draws the pooled rows: one panel per condition, each policy's difference from the reference
with its interval.

    predroute eval compare runs/eval/none runs/eval/vision [--out DIR]
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from predroute.errors import UserError
from predroute.eval.records import episode_key, read_all
from predroute.eval.tables import N_BOOT, condition_order, suite_order
from predroute.stats import bootstrap_ci, sign_test

PAIRED_CONFIG = ("backend", "seed")  # what must agree for the same trial to be the same episode


def load_evaluation(folder: Path) -> tuple[dict, dict]:
    """An evaluation's records by episode key, and its config: the config.json the evaluator writes when it
    starts (and checks a resume against), so a killed evaluation has one too; {} if absent."""
    folder = Path(folder)
    records = read_all(folder)
    if not records:
        raise UserError(f"{folder}: no episode records under {folder / 'records'} "
                        f"(expected the output folder of `predroute eval policy`)")
    path = folder / "config.json"
    return {episode_key(r): r for r in records}, json.loads(path.read_text()) if path.is_file() else {}


def paired_rows(reference: dict, other: dict, n_boot: int = N_BOOT, seed: int = 0) -> list[dict]:
    """Rows of the paired comparison of `other` against `reference` ({episode key: record} each) on the
    episodes both hold: scope (condition, suite or 'all'), n, both successes and the difference in %,
    its interval, won, lost and the sign test's p."""
    common = sorted(reference.keys() & other.keys())
    if not common:
        raise UserError("no episode is in both evaluations (different suites, conditions or trials?)")
    for key in common:
        if reference[key]["seed"] != other[key]["seed"]:
            raise UserError(f"episode {key} (suite, task, condition, trial) starts from seed {reference[key]['seed']} "
                            f"in one evaluation and {other[key]['seed']} in the other: not the same episodes "
                            f"(evaluate both with the same --seed and backend)")
    a = np.array([bool(reference[k]["success"]) for k in common], dtype=np.float64)
    b = np.array([bool(other[k]["success"]) for k in common], dtype=np.float64)
    conditions = list(dict.fromkeys(k[2] for k in common))
    rows = []
    for condition in conditions:
        in_condition = np.array([k[2] == condition for k in common])
        suites = suite_order(sorted({k[0] for k in common if k[2] == condition}))
        scopes = [("all", in_condition)] + [(s, in_condition & np.array([k[0] == s for k in common])) for s in suites]
        for suite, mask in scopes:
            x, y = a[mask], b[mask]
            won, lost = int(((y == 1) & (x == 0)).sum()), int(((x == 1) & (y == 0)).sum())
            diff = bootstrap_ci(100.0 * (y - x), n_boot=n_boot, seed=seed)
            rows.append({"condition": condition, "suite": suite, "n": int(mask.sum()),
                         "reference": 100.0 * float(x.mean()), "other": 100.0 * float(y.mean()),
                         "difference": diff.estimate, "low": diff.low, "high": diff.high,
                         "won": won, "lost": lost, "p": sign_test(won, lost)})
    return rows


def render(names: list[str], comparisons: dict[str, list[dict]], dropped: dict[str, int]) -> str:
    """One markdown table per policy compared with the reference (the first evaluation)."""
    out = []
    for name, rows in comparisons.items():
        out += [f"### {name} against {names[0]}", ""]
        if dropped.get(name):
            out += [f"{dropped[name]} episodes are in only one of the two evaluations and are left out.", ""]
        out += [f"| condition | suite | episodes | {names[0]} | {name} | difference [95% CI] | won | lost | sign test p |",
                "|---|---|---:|---:|---:|---|---:|---:|---:|"]
        for r in rows:
            out.append(f"| {r['condition']} | {r['suite']} | {r['n']} | {r['reference']:.1f} | {r['other']:.1f} | "
                       f"{r['difference']:+.1f} [{r['low']:+.1f}, {r['high']:+.1f}] | {r['won']} | {r['lost']} | "
                       f"{r['p']:.3g} |")
        out.append("")
    out.append("Success in % of the episodes both evaluations hold. Won: only the second policy succeeds; lost: "
               "only the reference does. Interval: paired episode bootstrap; p: exact two-sided sign test over "
               "the won and lost episodes.")
    return "\n".join(out) + "\n"


def pooled_rows(comparisons: dict[str, list[dict]]) -> dict[str, list[tuple[str, dict]]]:
    """{condition: [(policy name, its row over all suites), ...]}: what compare.png draws, conditions in
    Table 1's order (others after, by name), policies in the order compared."""
    out: dict[str, list[tuple[str, dict]]] = {}
    for name, rows in comparisons.items():
        for r in rows:
            if r["suite"] == "all":
                out.setdefault(r["condition"], []).append((name, r))
    return {c: out[c] for c in condition_order(out)}


def plot_compare(reference: str, comparisons: dict[str, list[dict]], path) -> str:
    """compare.png: per condition (one panel each, suites pooled) each policy's success minus the
    reference's in points, with its 95% paired interval and the won / lost episodes written beside it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from predroute.eval.tables import D1_LABELS
    from predroute.io import save_figure

    panels = pooled_rows(comparisons)
    names = list(comparisons)
    fig, axes = plt.subplots(1, len(panels), figsize=(1.0 + 2.3 * len(panels), 0.9 + 0.42 * len(names)),
                             sharey=True, squeeze=False)
    spans = [abs(v) for rows in panels.values() for _, r in rows for v in (r["low"], r["high"])]
    reach = max(1.0, *spans) * 1.15
    for ax, (condition, rows) in zip(axes[0], panels.items(), strict=True):
        y = [names.index(name) for name, _ in rows]
        est = np.array([r["difference"] for _, r in rows])
        err = np.array([[r["difference"] - r["low"] for _, r in rows], [r["high"] - r["difference"] for _, r in rows]])
        holds_zero = np.array([r["low"] <= 0 <= r["high"] for _, r in rows])
        ax.axvline(0, color="0.6", lw=0.8)
        for keep, colour in ((holds_zero, "0.35"), (~holds_zero, "tab:red")):
            if keep.any():
                ax.errorbar(est[keep], np.array(y)[keep], xerr=err[:, keep], fmt="o", ms=4, capsize=2, color=colour)
        for yi, (_, r) in zip(y, rows, strict=True):
            ax.annotate(f"{r['won']}/{r['lost']}", (reach, yi), xytext=(-2, 3), textcoords="offset points",
                        ha="right", fontsize=6, color="0.3")
        ax.set_xlim(-reach, reach)
        ax.set_title(f"{D1_LABELS.get(condition, condition)} ({rows[0][1]['reference']:.1f}%)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.set_xlabel("points", fontsize=7)
    axes[0][0].set_yticks(range(len(names)), names)
    axes[0][0].invert_yaxis()
    fig.suptitle(f"success minus {reference}'s on the same episodes (95% paired bootstrap; red: excludes 0; "
                 f"won/lost episodes)", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def compare(evaluations: Annotated[list[Path], tyro.conf.Positional], names: list[str] | None = None,
            out: Path | None = None, n_boot: int = N_BOOT, seed: int = 0) -> dict:
    """Compare closed-loop evaluations of several policies on the same episodes, each against the first.

    Args:
        evaluations: output folders of `predroute eval policy` made with the same --seed and backend; the
            first is the reference.
        names: a name per evaluation (default: the folder names).
        out: folder for compare.md, compare.json and compare.png (default: print only).
        n_boot: bootstrap resamples per interval.
        seed: seed of the bootstrap resamples.
    """
    from predroute.io import atomic_json, atomic_text
    from predroute.provenance import git_commit

    evaluations = [Path(e) for e in evaluations]
    if len(evaluations) < 2:
        raise UserError(f"expected at least two evaluation folders to compare, got {len(evaluations)}")
    names = list(names) if names else [e.name for e in evaluations]
    if len(names) != len(evaluations) or len(set(names)) != len(names):
        raise UserError(f"--names: expected {len(evaluations)} distinct names, one per evaluation, got {names}")
    loaded = [load_evaluation(e) for e in evaluations]
    (reference, ref_config), comparisons, dropped = loaded[0], {}, {}
    for folder, name, (records, config) in zip(evaluations[1:], names[1:], loaded[1:], strict=True):
        for field in PAIRED_CONFIG:
            if field in config and field in ref_config and config[field] != ref_config[field]:
                raise UserError(f"{folder / 'config.json'}: {field} is {config[field]!r}, and "
                                f"{evaluations[0] / 'config.json'} has {ref_config[field]!r}: the trials are not "
                                f"the same episodes")
        comparisons[name] = paired_rows(reference, records, n_boot, seed)
        dropped[name] = len(reference.keys() ^ records.keys())
    text = render(names, comparisons, dropped)
    print(text, end="")
    result = {"evaluations": {n: str(e) for n, e in zip(names, evaluations, strict=True)}, "reference": names[0],
              "comparisons": comparisons, "left_out": dropped, "n_boot": n_boot, "seed": seed, "commit": git_commit()}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        atomic_text(out / "compare.md", text)
        atomic_json(out / "compare.json", result)
        plot_compare(names[0], comparisons, out / "compare.png")
        print(f"wrote {out / 'compare.md'}, {out / 'compare.json'} and {out / 'compare.png'}")
    return result
