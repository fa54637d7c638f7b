"""Which of steps, batch, warm-up share and data size the RQ1 outcome is sensitive to at CPU scale
(issue 17 item 3; Appendix B.1's schedule at CPU scale).

For each variant of the `cpu` preset it trains the vision-token and the special-token model on the
same data and seed (reusing finished runs, resuming killed ones), then measures the effective rank of
each visual stream on the validation clips (Appendix B.3; 128 clips x 64 tokens), the statistic whose
ordering the paper reports (36.0 vs 6.3) and whose collapse for the special-token model is a training
dynamic. It prints one table, variant by variant, and writes `sensitivity.json` and
`sensitivity.md` into --out.

    OMP_NUM_THREADS=1 python benchmarks/preset_sensitivity.py --data DIR --out runs/sens --jobs 1 \
        --variants base warmup5 steps2000 batch32

A variant is `name` from VARIANTS; `base` is the `cpu` preset itself. `--interfaces` picks the models:
`vision` and `special` (RQ1's two, the default) and `gamma=G`, RQ2's aligned path at coupling G (its
`study rq2 --part aligned` run config), e.g. `--interfaces gamma=1 --variants base steps2000` asks whether
the gamma = 1 rank is a property of the preset's length.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

VARIANTS = {  # name -> TrainConfig fields changed from the cpu preset
    "base": {},
    "warmup5": {"warmup": 50},  # the paper's 5% warm-up share (200 of 4,000) instead of 20%
    "steps2000": {"steps": 2000, "warmup": 100},  # twice the steps, 5% warm-up
    "steps4000": {"steps": 4000, "warmup": 200},  # the paper's step count and warm-up
    "batch32": {"batch_size": 32},  # half the batch, same steps
    "batch128": {"batch_size": 128},  # the paper's batch
}


def aligned_gamma(interface: str) -> float | None:
    """`gamma=G` -> G (RQ2's aligned path), `vision` / `special` -> None; anything else is an error."""
    if interface in ("vision", "special"):
        return None
    try:
        if interface.startswith("gamma="):
            return float(interface.split("=", 1)[1])
    except ValueError:
        pass
    raise ValueError(f"--interfaces: {interface!r} is not vision, special or gamma=G (a number, e.g. gamma=1)")


def variant_config(name: str, interface: str, seed: int, data: str | None, preset: str = "cpu"):
    """The TrainConfig of one variant run: RQ1's (vision, special) or RQ2's aligned (gamma=G) run config
    of the preset, with the variant's fields changed."""
    gamma = aligned_gamma(interface)
    if gamma is None:
        from predroute.studies.rq1 import run_config

        cfg = run_config(preset, interface, seed, data, "ema", "learned")
    else:
        from predroute.studies import rq2

        cfg = rq2.run_config(preset, rq2.Condition(interface, dict(interface="aligned", gamma=gamma)), seed)
        cfg = cfg if data is None else dataclasses.replace(cfg, data=data)
    return dataclasses.replace(cfg, **VARIANTS[name])


def run_name(name: str, interface: str, seed: int) -> str:
    """A variant run's folder name: gamma=1 -> gamma-1 (RQ1's interfaces keep their earlier names)."""
    return f"{name}_{interface.replace('=', '-')}_seed{seed}"


def log_summary(log: list[dict], every: int = 1000) -> dict:
    """From a run's `metrics.jsonl` records: the last loss and target-residual norm, and the residual norm at
    every `every`-th step (whether the EMA target has settled by the end of the run)."""
    last = log[-1] if log else {}
    return {"final_loss": last.get("loss"), "final_residual_norm": last.get("residual_norm"),
            "residual_norm_by_step": {r["step"]: r["residual_norm"] for r in log
                                      if r.get("step", 0) % every == 0 and r.get("residual_norm") is not None}}


def train_and_rank(name: str, interface: str, seed: int, data: str | None, root: str, preset: str = "cpu") -> dict:
    """Train one variant run (or find it finished) and return its visual-stream effective rank."""
    import torch

    from predroute.data.clips import clip_starts
    from predroute.diagnostics.rank import encoder_rank
    from predroute.studies.rq1 import load_study_data
    from predroute.train import load_run, train
    from predroute.train.loop import read_metrics

    torch.set_num_threads(1)
    cfg = variant_config(name, interface, seed, data, preset)
    run_dir = Path(root) / "runs" / run_name(name, interface, seed)
    t0 = time.process_time()
    train(cfg, run_dir)
    train_cpu_s = time.process_time() - t0
    episodes, val_ids, _ = load_study_data(cfg)
    model = load_run(run_dir).eval()
    starts = clip_starts(episodes, cfg.horizon, val_ids)
    rank = encoder_rank(model, episodes, starts, "visual", n_clips=min(128, len(starts)))
    log = read_metrics(run_dir)
    return {"variant": name, "interface": interface, "seed": seed, "rank": rank.rank, "n_tokens": rank.n_tokens,
            "steps": cfg.steps, "batch": cfg.batch_size, "warmup": cfg.warmup, "lr": cfg.lr, **log_summary(log),
            "train_cpu_s_this_call": train_cpu_s}


def rank_table(rows: dict, variants, interfaces, seeds) -> str:
    """One line per variant and seed, a rank column per interface, and vision / special where both ran."""
    ratio = "vision" in interfaces and "special" in interfaces
    head = ["Variant", "steps", "batch", "warm-up", "seed", *[f"rank {i}" for i in interfaces], *(["ratio"] if ratio else [])]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for v in variants:
        for s in seeds:
            cells = [rows[(v, i, s)] for i in interfaces]
            a = cells[0]
            line = [v, str(a["steps"]), str(a["batch"]), str(a["warmup"]), str(s), *[f"{c['rank']:.1f}" for c in cells]]
            if ratio:
                line.append(f"{rows[(v, 'vision', s)]['rank'] / max(rows[(v, 'special', s)]['rank'], 1e-9):.2f}")
            lines.append("| " + " | ".join(line) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=None, help="LIBERO-layout file or folder (default: the tabletop cache)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--variants", nargs="+", default=["base", "warmup5", "steps2000", "batch32"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--interfaces", nargs="+", default=["vision", "special"],
                    help="vision, special (RQ1) and gamma=G (RQ2's aligned path at coupling G)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--preset", default="cpu", help="the preset the variants change (smoke: a quick check)")
    args = ap.parse_args()
    from predroute.provenance import git_commit

    git_commit()  # read now, so the file written at the end names the code that ran
    from predroute.errors import UserError
    from predroute.io import atomic_json, atomic_text
    from predroute.provenance import provenance
    from predroute.studies.workers import run_tasks

    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"--variants: unknown {unknown}; expected some of {sorted(VARIANTS)}")
    for interface in args.interfaces:  # refuse a misspelt one before any training
        try:
            aligned_gamma(interface)
        except ValueError as err:
            raise SystemExit(str(err)) from err
    tasks = {(v, i, s): (v, i, s, args.data, args.out, args.preset) for v in args.variants for i in args.interfaces
             for s in args.seeds}
    try:
        rows = run_tasks(train_and_rank, tasks, args.jobs, label="variant runs", name=lambda k: f"{k[0]} {k[1]} seed {k[2]}")
    except UserError as err:
        raise SystemExit(f"preset_sensitivity: {err}") from err
    table = rank_table(rows, args.variants, args.interfaces, args.seeds)
    print(table)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_json(out / "sensitivity.json", {"data": args.data, "rows": [rows[k] for k in tasks],
                                           "provenance": provenance(variants={v: VARIANTS[v] for v in args.variants})},
                indent=1)
    atomic_text(out / "sensitivity.md", f"Effective rank of the visual stream (128 validation clips x 64 tokens), "
                f"cpu preset variants, data {args.data or 'tabletop object (cache)'}.\n\n{table}\n")


if __name__ == "__main__":
    main()
