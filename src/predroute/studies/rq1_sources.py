"""RQ1 on several data sources, side by side with the paper (Tables B.2 and B.3 columns).

`predroute study rq1-sources --studies tabletop=runs/rq1 libero=runs/rq1_libero --out DIR` reads the
`results.json` of finished RQ1 studies (`predroute study rq1`, one per source) and writes
`side_by_side.md` and `side_by_side.json`: one row per statistic (effective ranks, gap closure, change
slopes, the near-center probes), one column per source (mean ± std over its seeds) and the paper's
value (LIBERO-Object, 12 x 192 ViT, five seeds; Tables B.2 and B.3), and below them, for every
vision-vs-special comparison the paper makes, whether each source orders the two interfaces the way
the paper does. The point is that the embedded default and real frames tell the same story; whether
either agrees with the paper is a finding, reported, not a target.
"""

from __future__ import annotations

import json
from pathlib import Path

from predroute.errors import UserError
from predroute.io import atomic_json, atomic_text, json_safe
from predroute.stats.aggregate import format_cell

# The paper's Tables B.2 and B.3 (mean, std over five seeds); gap closure in percent.
PAPER = {
    ("rank", "vision/visual"): (36.0, 0.5), ("rank", "special/visual"): (6.3, 5.1),
    ("rank", "special/special"): (7.4, 5.7),
    ("gap_closure", "vision"): (45.0, 1.2), ("gap_closure", "special"): (0.3, 2.9),
    ("gap_closure_moving", "vision"): (56.4, 1.6), ("gap_closure_moving", "special"): (3.0, 2.2),
    ("decoded_change_slope", "vision"): (0.535, 0.035), ("decoded_change_slope", "special"): (0.013, 0.044),
    ("oracle_change_slope", "vision"): (0.925, 0.012), ("oracle_change_slope", "special"): (1.014, 0.017),
    ("position", "vision/visual"): (0.939, 0.005), ("position", "special/visual"): (0.577, 0.193),
    ("identity", "vision/visual"): (0.931, 0.024), ("identity", "special/visual"): (0.649, 0.128),
    ("displacement", "vision/visual"): (0.796, 0.020), ("displacement", "special/visual"): (0.529, 0.121),
    ("action", "vision/visual"): (0.631, 0.022), ("action", "special/visual"): (0.351, 0.190),
    ("geometry", "vision/visual"): (0.527, 0.018), ("geometry", "special/visual"): (0.556, 0.102),
}
PERCENT = {"gap_closure", "gap_closure_moving"}
DECODER_STATS = ("gap_closure", "gap_closure_moving", "decoded_change_slope", "oracle_change_slope")
ROWS = (  # (statistic, column, label)
    ("rank", "vision/visual", "Effective rank, vision-token visual"),
    ("rank", "special/visual", "Effective rank, special-token visual"),
    ("rank", "special/special", "Effective rank, special-token stream"),
    ("gap_closure", "vision", "All-pixel gap closure (%), vision"),
    ("gap_closure", "special", "All-pixel gap closure (%), special"),
    ("gap_closure_moving", "vision", "Moving-pixel gap closure (%), vision"),
    ("gap_closure_moving", "special", "Moving-pixel gap closure (%), special"),
    ("decoded_change_slope", "vision", "Decoded-change slope, vision"),
    ("decoded_change_slope", "special", "Decoded-change slope, special"),
    ("oracle_change_slope", "vision", "Oracle-change slope, vision"),
    ("oracle_change_slope", "special", "Oracle-change slope, special"),
    *((p, c, f"{p.capitalize()} probe (near), {'vision' if c.startswith('vision') else 'special'} visual")
      for p in ("position", "identity", "displacement", "action", "geometry") for c in ("vision/visual", "special/visual")),
)
# The paper's vision-vs-special comparisons: (statistic, vision column, special column)
COMPARISONS = (("rank", "vision/visual", "special/visual"), ("gap_closure", "vision", "special"),
               ("gap_closure_moving", "vision", "special"), ("decoded_change_slope", "vision", "special"),
               *((p, "vision/visual", "special/visual") for p in ("position", "identity", "displacement", "action", "geometry")))


def cell(results: dict, stat: str, col: str) -> dict | None:
    """{"mean", "std", "seeds"} of one statistic in an RQ1 results.json (None where not computed)."""
    agg = results["aggregate"]
    if stat == "rank":
        return agg["rank"].get(col)
    if stat in DECODER_STATS:
        dec = agg["decoder"].get(col)
        return None if dec is None else dec["all"].get(stat)
    probe = agg["probes"].get(col, {}).get(stat)
    return None if probe is None else probe["near"]


def read_study(spec: str) -> tuple[str, dict]:
    """'LABEL=DIR' -> (label, the study's results.json)."""
    if "=" not in spec:
        raise UserError(f"--studies {spec!r}: expected LABEL=DIR (a finished `predroute study rq1` folder)")
    label, folder = spec.split("=", 1)
    path = Path(folder) / "results.json"
    if not path.is_file():
        raise UserError(f"--studies {spec!r}: {path} does not exist (run `predroute study rq1 --out {folder}` first)")
    results = json.loads(path.read_text())
    if "aggregate" not in results or "study" not in results:
        raise UserError(f"{path}: not an RQ1 results.json (expected 'study' and 'aggregate' keys)")
    return label, results


def _fmt(c: dict | None, stat: str) -> str:
    if c is None or c.get("mean") is None:
        return "n/a"
    return format_cell(c, 100.0 if stat in PERCENT else 1.0, 1 if stat in PERCENT or stat == "rank" else 3,
                       missing="n/a")


def ordering(c_vision: dict | None, c_special: dict | None) -> str | None:
    """'>', '<' or '=' (vision against special, seed means), None where either is missing."""
    if not c_vision or not c_special or c_vision.get("mean") is None or c_special.get("mean") is None:
        return None
    v, s = c_vision["mean"], c_special["mean"]
    return "=" if abs(v - s) <= 1e-9 * max(1.0, abs(v), abs(s)) else (">" if v > s else "<")


def _seeds(results: dict) -> str:
    n = len(results["study"]["seeds"])
    return f"{n} seed" + ("" if n == 1 else "s")


def decoder_configs(studies: dict[str, dict]) -> tuple[dict[str, dict | None], list[str]]:
    """({label: the decoder config its results.json records, or None}, the config fields on which two
    recording sources differ). Gap closure and the change slopes are readings of that decoder, so they
    compare across sources only when the decoders are the same (a recalibrated preset keeps its name)."""
    configs = {lab: res.get("provenance", {}).get("configs", {}).get("decoder") for lab, res in studies.items()}
    known = [c for c in configs.values() if c]
    fields = sorted({k for c in known for k in c})
    differ = [k for k in fields if len({json.dumps(c.get(k), sort_keys=True) for c in known}) > 1]
    return configs, differ


def side_by_side(studies: dict[str, dict]) -> tuple[str, dict]:
    """(markdown, json) of the RQ1 studies {label: results.json} beside the paper."""
    labels = list(studies)
    configs, differ = decoder_configs(studies)
    head = "| Statistic | " + " | ".join(f"{lab} ({_seeds(studies[lab])})" for lab in labels) + " | Paper |"
    lines = [head, "|---|" + "---:|" * (len(labels) + 1)]
    table = {}
    for stat, col, label in ROWS:
        cells = {lab: cell(studies[lab], stat, col) for lab in labels}
        mean, std = PAPER.get((stat, col), (None, None))
        paper = "n/a" if mean is None else (f"{mean:.1f} ± {std:.1f}" if stat in PERCENT or stat == "rank" else f"{mean:.3f} ± {std:.3f}")
        lines.append(f"| {label} | " + " | ".join(_fmt(cells[lab], stat) for lab in labels) + f" | {paper} |")
        table[f"{stat}/{col}"] = {**cells, "paper": None if mean is None else {"mean": mean, "std": std}}
    lines += ["", "Vision against special (seed means) for each comparison the paper makes:", "",
              "| Comparison | " + " | ".join(labels) + " | Paper | Sources agree |", "|---|" + "---|" * (len(labels) + 2)]
    orders = {}
    for stat, cv, cs in COMPARISONS:
        got = {lab: ordering(cell(studies[lab], stat, cv), cell(studies[lab], stat, cs)) for lab in labels}
        pv, ps = PAPER[(stat, cv)][0], PAPER[(stat, cs)][0]
        paper = ">" if pv > ps else "<"
        known = [o for o in got.values() if o is not None]
        agree = "n/a" if len(known) < 2 else ("yes" if len(set(known)) == 1 else "no")
        if differ and stat in DECODER_STATS and len(known) >= 2:
            agree += " (decoders differ)"
        name = f"{stat} ({cv} vs {cs})"
        lines.append(f"| {name} | " + " | ".join(o or "n/a" for o in got.values()) + f" | {paper} | {agree} |")
        orders[name] = {**got, "paper": paper, "sources_agree": agree}
    note = ("Probes are the near-center split (R^2; identity accuracy). Std is over each source's seeds "
            "(n/a for one seed). Sources: " + "; ".join(f"{lab}: data {studies[lab]['study'].get('data') or 'embedded tabletop'}, "
                                                        f"commit {studies[lab].get('provenance', {}).get('commit', 'not recorded')}"
                                                        for lab in labels) + ".")
    if differ:
        what = "; ".join(f"{k}: " + ", ".join(f"{lab} {json.dumps(c.get(k)) if c else 'not recorded'}"
                                              for lab, c in configs.items()) for k in differ)
        note += ("\n\nThe sources' decoders differ, so the gap-closure and change-slope rows read different "
                 f"instruments and their cross-source agreement is marked: {what}.")
    return "\n".join(lines) + f"\n\n{note}\n", {"rows": table, "orderings": orders,
                                                  "decoder_configs": configs, "decoder_configs_differ": differ}


def main(studies: tuple[str, ...], out: str = "runs/rq1_sources") -> dict:
    """RQ1 studies of several data sources side by side with the paper (Tables B.2, B.3 columns).

    Args:
        studies: LABEL=DIR pairs, each DIR a finished `predroute study rq1` output folder.
        out: folder for side_by_side.md and side_by_side.json.
    """
    if len(studies) < 1:
        raise UserError("--studies: expected at least one LABEL=DIR")
    read = dict(read_study(s) for s in studies)
    if len(read) != len(studies):
        raise UserError("--studies: a label is repeated")
    text, data = side_by_side(read)
    from predroute.provenance import provenance

    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    atomic_text(root / "side_by_side.md", "# RQ1 by data source, beside the paper\n\n" + text)
    atomic_json(root / "side_by_side.json", json_safe({**data, "studies": dict(zip(read, studies, strict=True)),
                                                       "provenance": provenance()}), indent=1)
    print(text)
    return data
