"""The RQ3 study's diagnostics of its policy runs (Appendix D.3, D.4; Section 6's association), through
`predroute.diagnostics.policy_audit`:

- Table D.3: the same-region share of the forecast-loss gradient at the prefix input and prefix layers
  (`policy_credit`, on each run's own unperturbed training frames) for every forecasting variant,
  mean ± std over seeds (chance 1/16);
- Table D.4: held-out-task ridge probes of the main-camera tokens under object-position shift
  (`layer_probes`) at every probed layer, on one frame bank shared by every checkpoint
  (`frame_bank`: unperturbed, position and environment conditions), mean ± std over seeds;
- the association: Pearson r (Fisher interval) between one layer's object-displacement R^2 and
  position-shift success over every run of the study (`association`), with its scatter plot.

Per-run results are cached in OUT/diagnostics/<run>.json under the audit scale and the bank's seed,
so a rerun recomputes nothing; the bank lives in OUT/diagnostics/bank.npz (bank_<rule>.npz under a
grasp rule other than strict). The bank is drawn from the tabletop suites, under the policies' grasp
rule, whatever `--data` the policies trained on.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from predroute.errors import UserError
from predroute.io import atomic_json, atomic_text
from predroute.stats.aggregate import format_cell, seed_cell

BANK_SEED = 0


@dataclass(frozen=True)
class AuditScale:
    """How large the diagnostics are at one preset (the paper: 60 frames per suite; a bank of up to
    3,000 frames per probe)."""

    credit_frames: int  # unperturbed training frames per suite of the credit audit
    credit_episodes: int  # demonstrations per suite they are drawn from
    bank_suites: tuple[str, ...]  # tabletop suites of the probe bank
    bank_tasks: int | None  # tasks per suite (None: all; >= 5 for five held-out task groups)
    bank_episodes: int  # bank episodes per task and condition
    bank_frames: int  # bank frames per episode


SUITES = ("object", "spatial", "goal", "long")
SCALES = {"paper": AuditScale(60, 20, SUITES, None, 2, 8), "cpu": AuditScale(60, 20, SUITES, None, 2, 8),
          "smoke": AuditScale(4, 2, ("object", "spatial"), 5, 1, 3)}
# Table D.3 of the paper (pi0.5, 18 layers): Prefix, L6, L11, L14, L17
PAPER_D3 = {"special16": "0.13, 0.10, 0.12, 0.12, 0.08", "special_full": "0.31, 0.43, 0.55, 0.61, 0.29",
            "anchored_full": "0.55, 0.67, 0.77, 0.80, 0.82", "vision": "0.70, 0.80, 0.88, 0.91, 0.96"}
# Table D.4 of the paper (final layer, position shift): baseline, special-token M=16, vision-token, shuffled
PAPER_D4 = {"object_displacement": "0.360, 0.428, 0.504, 0.419", "eef_displacement": "0.738, 0.759, 0.793, 0.765",
            "object_position": "0.413, 0.450, 0.545, 0.539", "object_to_gripper": "0.508, 0.543, 0.621, 0.613"}

# Table D.5 of the paper (the M = N = 256 controls, three matched seeds): future displacement R^2 at L10, L12,
# L14 and object position R^2 at L12 (of 18 layers)
PAPER_D5 = {"special_full": ("0.353 ± 0.040", "0.410 ± 0.052", "0.430 ± 0.035", "0.473 ± 0.101"),
            "anchored_full": ("0.460 ± 0.040", "0.467 ± 0.025", "0.467 ± 0.025", "0.357 ± 0.025")}
D5_ROWS = {"special_full": "Variable index", "anchored_full": "Anchored index"}


def association_layer(depth: int) -> int:
    """The probed layer nearest two thirds of the depth (the paper's r = 0.82 reads layer 12 of 18)."""
    from predroute.diagnostics.policy_audit import default_layers

    return min(default_layers(depth), key=lambda layer: (abs(layer - 2 * depth / 3), -layer))


def bank_path(root: Path, grasp: str) -> Path:
    return root / "diagnostics" / ("bank.npz" if grasp == "strict" else f"bank_{grasp}.npz")


def audit_key(scale: AuditScale, grasp: str) -> dict:
    """What a cached per-run record was computed under (the bank's rule only when not the default, so
    the strict study's caches stay valid)."""
    return {"scale": asdict(scale), "bank_seed": BANK_SEED, **({} if grasp == "strict" else {"bank_grasp": grasp})}


def ensure_bank(root: Path, cfg, scale: AuditScale) -> Path:
    """OUT/diagnostics/bank[_<rule>].npz, built (seeded) at the policies' camera size, wrist, horizon and
    grasp rule when missing."""
    from predroute.diagnostics.policy_audit import frame_bank, save_bank

    path = bank_path(root, cfg.grasp)
    if not path.is_file():
        print(f"RQ3: building the probe frame bank {path}", flush=True)
        bank = frame_bank(cfg.data_size, cfg.model.wrist, scale.bank_suites, episodes_per_task=scale.bank_episodes,
                          frames_per_episode=scale.bank_frames, horizon=cfg.model.horizon,
                          tasks_per_suite=scale.bank_tasks, seed=BANK_SEED, grasp=cfg.grasp)
        save_bank(bank, path)
    return path


def audit_run(run_dir: str, variant: str, bank: str, scale: AuditScale, cache: str, key: dict) -> dict:
    """{"probes": {layer: {probe: R^2}}, "credit": {layer: {...}} (forecasting variants)} of one run,
    read from `cache` when it was written under the same `key` (`audit_key`)."""
    from predroute.diagnostics.policy_audit import layer_probes, load_bank, policy_credit

    cached = read_cached(Path(cache), key)
    if cached is not None:
        return cached
    record = {"probes": layer_probes(run_dir, load_bank(bank), condition="position")}
    if variant != "none":
        record["credit"] = policy_credit(run_dir, frames_per_suite=scale.credit_frames,
                                         episodes_per_suite=scale.credit_episodes, seed=0)["layers"]
    record = json.loads(json.dumps(_str_keys(record)))
    atomic_json(Path(cache), {**key, **record})
    return record


def _str_keys(x):
    return {str(k): _str_keys(v) for k, v in x.items()} if isinstance(x, dict) else x


def read_cached(path: Path, key: dict) -> dict | None:
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    return record if {k: record.pop(k, None) for k in key} == json.loads(json.dumps(key)) else None


def seeds_of(seeds, variant: str) -> list[int]:
    """A variant's training seeds: `seeds` is one sequence for every variant, or {variant: seeds} (a study
    written with --finished-only, where each variant has the seeds it has finished)."""
    return list(seeds[variant] if isinstance(seeds, dict) else seeds)


def seeds_phrase(seeds, variants) -> str:
    """'3 seed(s)' when every variant has as many seeds, else each variant's seeds ('none 0, 1; vision 0')."""
    counts = {len(seeds_of(seeds, v)) for v in variants}
    if len(counts) <= 1:
        return f"{counts.pop() if counts else 0} seed(s)"
    return "each variant's finished seeds (" + "; ".join(
        f"{v} {', '.join(map(str, seeds_of(seeds, v)))}" for v in variants) + ")"


def _layers(records, field: str) -> list[str]:
    return sorted({layer for r in records if field in r for layer in r[field]}, key=int)


def _layer_label(layer: str) -> str:
    return "Prefix" if int(layer) == 0 else f"L{layer}"


def table_d3(records: dict, variants, seeds, labels: dict) -> str:
    """Table D.3's layout: same-region share per layer, one row per forecasting variant (mean ± std over seeds)."""
    rows = [v for v in variants if v != "none"]
    layers = _layers([records[v, s] for v in rows for s in seeds_of(seeds, v)], "credit")
    head = "| Interface | " + " | ".join(_layer_label(layer) for layer in layers) + " | Paper (Prefix, L6, L11, L14, L17) |"
    lines = [head, "|---|" + "---:|" * (len(layers) + 1)]
    for v in rows:
        cells = [format_cell(seed_cell([records[v, s]["credit"][layer]["same_region_share"]
                                        for s in seeds_of(seeds, v)]))
                 for layer in layers]
        lines.append(f"| {labels[v]} | " + " | ".join(cells) + f" | {PAPER_D3.get(v, '--')} |")
    return ("**Spatial delivery of forecast supervision** (Table D.3 layout): same-region share of the forecast-"
            f"loss gradient at the prefix input and prefix layers, mean ± std over {seeds_phrase(seeds, rows)}; chance "
            "1/16 = 0.0625.\n\n" + "\n".join(lines) + "\n")


def table_d4(records: dict, variants, seeds, labels: dict) -> str:
    """Table D.4's layout (final probed layer, targets x variants) and every probed layer (variants x
    layers x targets), held-out-task R^2 under object-position shift, mean ± std over seeds."""
    from predroute.diagnostics.policy_audit import POLICY_PROBES

    layers = _layers([records[v, s] for v in variants for s in seeds_of(seeds, v)], "probes")
    cell = lambda v, layer, p: format_cell(seed_cell([records[v, s]["probes"][layer][p]  # noqa: E731
                                                      for s in seeds_of(seeds, v)]))
    last = layers[-1]
    lines = [f"**Visual-token probes under object-position shift** (Table D.4 layout, layer {last}, the last "
             f"probed): held-out-task ridge R², mean ± std over {seeds_phrase(seeds, variants)}.", "",
             "| Target | " + " | ".join(labels[v] for v in variants) + " | Paper (baseline, M=16, vision, shuffled) |",
             "|---|" + "---:|" * (len(variants) + 1)]
    lines += [f"| {p} | " + " | ".join(cell(v, last, p) for v in variants) + f" | {PAPER_D4[p]} |" for p in POLICY_PROBES]
    lines += ["", "**Every probed layer** (0 = the prefix input):", "",
              "| Variant | Layer | " + " | ".join(POLICY_PROBES) + " |", "|---|---:|" + "---:|" * len(POLICY_PROBES)]
    lines += [f"| {labels[v]} | {_layer_label(layer)} | " + " | ".join(cell(v, layer, p) for p in POLICY_PROBES) + " |"
              for v in variants for layer in layers]
    return "\n".join(lines) + "\n"


def table_d5(records: dict, variants, seeds, depth: int) -> str | None:
    """Table D.5's layout, the M = N controls with native (variable) against anchored rotary indices:
    object-displacement R^2 at every probed layer after the prefix input, and object position at the
    association layer as the control (the paper: L10, L12, L14 and L12 of 18); None unless both run."""
    if not all(v in variants for v in D5_ROWS):
        return None
    layers = [layer for layer in _layers([records[v, s] for v in D5_ROWS for s in seeds_of(seeds, v)], "probes")
              if int(layer) > 0]
    at = str(association_layer(depth))
    cell = lambda v, layer, p: format_cell(seed_cell([records[v, s]["probes"][layer][p]  # noqa: E731
                                                      for s in seeds_of(seeds, v)]))
    lines = [f"**Representation probes for the M = N controls** (Table D.5 layout): held-out-task ridge R² under "
             f"object-position shift, mean ± std over {seeds_phrase(seeds, D5_ROWS)}. Future displacement at every probed "
             f"layer, current object position at {_layer_label(at)} as the control.", "",
             "| Variant | " + " | ".join(f"Future disp. {_layer_label(layer)}" for layer in layers)
             + f" | Position {_layer_label(at)} |", "|---|" + "---:|" * (len(layers) + 1)]
    lines += [f"| {label} | " + " | ".join(cell(v, layer, "object_displacement") for layer in layers)
              + f" | {cell(v, at, 'object_position')} |" for v, label in D5_ROWS.items()]
    lines += ["", "Paper (pi0.5, 18 layers):", "", "| Variant | Future disp. L10 | L12 | L14 | Position L12 |",
              "|---|---:|---:|---:|---:|"]
    lines += [f"| {label} | " + " | ".join(PAPER_D5[v]) + " |" for v, label in D5_ROWS.items()]
    return "\n".join(lines) + "\n"


def study_association(records: dict, position_success: dict, layer: int, path: Path) -> dict:
    """Pearson r of layer `layer`'s object-displacement R^2 against position-shift success over every run
    (`policy_audit.association`, scatter at `path`); {"undefined": reason} when it has none (fewer than
    four runs, a constant input)."""
    from predroute.diagnostics.policy_audit import association
    from predroute.studies.rq3 import run_name

    points = [(run_name(*k), r["probes"][str(layer)]["object_displacement"], position_success[k])
              for k, r in records.items()]
    try:
        return association(points, path, layer=layer)
    except UserError as err:
        path.unlink(missing_ok=True)
        return {"undefined": str(err), "layer": layer,
                "points": [{"name": n, "r2": a, "success": b} for n, a, b in points]}


def write_audit(root: Path, records: dict, variants, seeds, labels: dict, position_success: dict | None,
                depth: int) -> dict:
    """table_d3.md, table_d4.md, table_d5.md (with both M = N variants), association.png; returns
    {"records", "association"} for results.json."""
    forecasting = [v for v in variants if v != "none"]
    if forecasting:
        atomic_text(root / "table_d3.md", table_d3(records, variants, seeds, labels))
    atomic_text(root / "table_d4.md", table_d4(records, variants, seeds, labels))
    d5 = table_d5(records, variants, seeds, depth)
    if d5 is None:
        (root / "table_d5.md").unlink(missing_ok=True)  # an earlier call's, of other variants
    else:
        atomic_text(root / "table_d5.md", d5)
    assoc = {"undefined": "the study has no position condition"} if position_success is None else \
        study_association(records, position_success, association_layer(depth), root / "association.png")
    if "r" in assoc:
        print(f"RQ3 association (layer {assoc['layer']}): r = {assoc['r']:.2f} [{assoc['low']:.2f}, "
              f"{assoc['high']:.2f}] over {assoc['n']} runs", flush=True)
    return {"records": {f"{v}_seed{s}": r for (v, s), r in records.items()}, "association": assoc}


def position_success(evals: dict) -> dict | None:
    """{(variant, seed): position-shift success %, mean over suites}, or None without a position condition."""
    from predroute.studies.rq3 import condition_means

    if "position" not in next(iter(evals.values()))["cfg"].conditions:
        return None
    return {k: condition_means(e["results"]["success"], ["position"])[0] for k, e in evals.items()}
