"""`predroute protocol sheets` and `predroute protocol score`: the blind real-robot protocol
(Appendix E.2) on the command line. The printed score layout follows Table E.3."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from predroute.errors import check_number
from predroute.io import atomic_json, atomic_text
from predroute.stats.protocol import KEY_WARNING, write_sheets
from predroute.stats.scoring import pairwise_sign_tests, read_key, read_trials, stage_counts, success_table


def sheets(
    policies: list[str],
    blocks: Path,
    out: Path,
    trials: int = 3,
    seed: int = 0,
    format: Literal["md", "csv"] = "md",
    stages: list[str] | None = None,
    force: bool = False,
) -> int:
    """Write one blind operator sheet per block, a blank trials CSV, and the key (kept apart).

    Args:
        policies: Policy names (at least two); they appear only in the key, never on a sheet.
        blocks: blocks.csv with columns block, condition, instruction, layout_id
            [, reference_photo, ood, task, notes] (see docs/protocol.md).
        out: Output folder: sheets/<block>.<format>, trials_template.csv, key/key.json.
        trials: Trials per policy and block (three in the paper).
        seed: Seed of the slot assignment and of the matched noise seeds.
        format: Sheet format, Markdown or CSV.
        stages: Optional intermediate stages to score, e.g. lid_removed (columns stage_<name>).
        force: Rewrite the sheets in an --out that holds the same key (never the key itself).
    """
    paths = write_sheets(policies, blocks, trials, seed, out, fmt=format, stages=stages or [], force=force)
    n = len(list(paths["sheets"].glob(f"*.{format}")))
    print(f"wrote {n} sheets to {paths['sheets']} and the blank trials log {paths['template']}")
    print(f"wrote the key to {paths['key']}")
    print(f"WARNING: {KEY_WARNING}", file=sys.stderr)
    return 0


def _pct(cell: dict) -> str:
    return f"{cell['percent']:.0f} [{cell['low']:.0f}, {cell['high']:.0f}]"


def format_results(results: dict) -> str:
    """Markdown: Table E.3 success with block-bootstrap intervals, sign tests, stage counts."""
    table = results["success"]
    lines = ["## Blind real-robot success (% with 95% block-bootstrap interval; blocks in parentheses)", ""]
    lines.append("| Policy | " + " | ".join(f"{c} ({col['blocks']})" for c, col in table.items()) + " |")
    lines.append("|---|" + "---|" * len(table))
    for p in results["policies"]:
        lines.append(f"| {p} | " + " | ".join(_pct(col[p]) for col in table.values()) + " |")
    for scope, tests in results["sign_tests"].items():
        if not tests:
            continue
        lines += ["", f"## Paired sign tests over {scope} blocks (exact, two-sided; ties dropped)", ""]
        lines += ["| A vs B | blocks | A wins | A losses | ties | p |", "|---|---|---|---|---|---|"]
        for pair, t in tests.items():
            lines.append(f"| {pair} | {t['blocks']} | {t['wins']} | {t['losses']} | {t['ties']} | {t['p']:.3f} |")
    if results["stages"]:
        names = list(results["stages"])
        lines += ["", "## Stage counts (runs that reached the stage / runs scored for it)", ""]
        lines += ["| Policy | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for p in results["policies"]:
            lines.append(f"| {p} | " + " | ".join("{}/{}".format(*results["stages"][s][p]) for s in names) + " |")
    return "\n".join(lines) + "\n"


def score(
    trials_csv: Annotated[Path, tyro.conf.Positional],
    key: Path,
    out: Path | None = None,
    n_boot: int = 10000,
    seed: int = 0,
    allow_missing: bool = False,
) -> int:
    """Un-blind scored trials with the key and print the Table E.3 layout.

    Args:
        trials_csv: Scored trials: columns block, slot, trial, success [, stage_<name>, run, noise_seed].
        key: The key file written by `protocol sheets` (DIR/key/key.json).
        out: Optional folder for results.json and table.md (read by `predroute report`).
        n_boot: Bootstrap resamples of blocks.
        seed: Seed of the block bootstrap.
        allow_missing: Score with runs missing (blank success); blocks lacking a policy are dropped.
    """
    check_number("--n-boot", n_boot, low=1, integer=True)
    k = read_key(key)
    scored = read_trials(trials_csv, k, allow_missing=allow_missing)
    results = {
        "policies": k["policies"],
        "success": success_table(scored, n_boot=n_boot, seed=seed),
        "sign_tests": {"OOD": pairwise_sign_tests(scored, "OOD") if any(b["ood"] for b in k["blocks"]) else {},
                       "all": pairwise_sign_tests(scored, "all")},
        "stages": stage_counts(scored),
        "n_boot": n_boot,
        "bootstrap_seed": seed,
    }
    text = format_results(results)
    print(text, end="")
    if out is not None:
        atomic_json(Path(out) / "results.json", results)
        atomic_text(Path(out) / "table.md", text)
    return 0
