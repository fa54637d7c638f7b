"""Benchmark: calibrate the decoded-forecast decoder (Appendix B.2) as an instrument, on the frozen
target features of trained runs, independently of the interface it will measure.

For each run and each decoder variant (overrides of a decoder preset) it fits D with
`fit_decoder_for`, evaluates it with `run_decoder` (the study's own code path), and prints side by
side: the oracle-change slope and intercept, copy and oracle MSE, the gripper-window reconstruction
error of D(z_t) against o_t (a window around the ground-truth end-effector pixel; n/a when the data
carry no ground truth) with its R^2 against the evaluation frames' mean image (0: D paints the
average scene there; 1: exact), and the fit time in CPU seconds on one thread.

    python benchmarks/decoder_calibration.py RUN_DIR [RUN_DIR ...] [--base cpu]
        [--variants cpu,lr3e-3,seed=1,...] [--out DIR]
    python benchmarks/decoder_calibration.py --spread --out DIR   # DIR/spread.md: the slope over decoder seeds

Tabletop runs read their data from the tabletop cache (set PREDROUTE_CACHE to the cache they
trained with). Writes DIR/rows.json (one row per run x variant) when --out is given.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from predroute.diagnostics.decoder import (  # noqa: E402
    decoder_episodes,
    fit_decoder_for,
    get_decoder_preset,
    run_decoder,
    to_float_images,
)
from predroute.diagnostics.probes import eval_mode, extract, gather_frames  # noqa: E402
from predroute.errors import UserError  # noqa: E402
from predroute.io import atomic_text, json_safe  # noqa: E402

torch.set_num_threads(1)

VARIANTS = {  # overrides of the base preset
    "cpu": {},
    "lr3e-3": {"lr": 3e-3},
    "lr5e-3": {"lr": 5e-3},
    "steps1600": {"steps": 1600},
    "steps2400": {"steps": 2400},
    "mse2": {"mse_weight": 2.0},
    "mse8": {"mse_weight": 8.0},
    "wide": {"channels": (128, 96, 64, 32)},
    "narrow_out": {"channels": (96, 64, 32)},
    "fit4096": {"max_fit_frames": 4096},
    "batch16": {"batch_size": 16},
    "lr3e-3_mse2": {"lr": 3e-3, "mse_weight": 2.0},
    "lr3e-3_steps1600": {"lr": 3e-3, "steps": 1600},
    "lr3e-3_mse2_steps1600": {"lr": 3e-3, "mse_weight": 2.0, "steps": 1600},
    "edge1": {"edge_weight": 1.0},
    "lr3e-3_edge1": {"lr": 3e-3, "edge_weight": 1.0},
    "lr3e-3_mse2_edge1": {"lr": 3e-3, "mse_weight": 2.0, "edge_weight": 1.0},
    "lr3e-3_edge1_steps1200": {"lr": 3e-3, "edge_weight": 1.0, "steps": 1200},
}


def parse_variant(name: str) -> dict:
    """A named variant, or inline `key=value;key=value` overrides (channels as 96/64/32)."""
    if name in VARIANTS:
        return VARIANTS[name]
    out = {}
    for part in filter(None, name.split(";")):
        key, _, value = part.partition("=")
        if key == "channels":
            out[key] = tuple(int(c) for c in value.split("/"))
        elif key in ("steps", "batch_size", "max_fit_frames", "max_eval_clips", "seed"):
            out[key] = int(value)
        elif key in ("lr", "mse_weight", "edge_weight"):
            out[key] = float(value)
        else:
            raise UserError(f"--variants: {name!r} is neither one of {sorted(VARIANTS)} nor key=value;... overrides")
    return out


def gripper_window_error(model, decoder, episodes, starts: np.ndarray, half: int,
                         batch: int = 32) -> dict[str, float]:
    """Reconstruction D(z_t) vs o_t in a (2 half + 1)^2 window around the end-effector pixel of each
    clip start (n, 2): pooled MSE, the whole-frame MSE, and R^2 of the window against the mean frame."""
    if any(episodes[int(e)].gt is None for e in starts[:, 0]):
        return {"gripper_mse": float("nan"), "gripper_r2": float("nan"), "recon_mse": float("nan")}
    z = extract(model.target_features, episodes, starts, 0, batch, None, model)
    frames = gather_frames(episodes, starts)
    with torch.no_grad(), eval_mode(decoder):
        dec = torch.cat([decoder(z[i:i + batch].float()) for i in range(0, len(z), batch)])
    true = to_float_images(frames)
    mean = true.mean(0, keepdim=True)
    H, W = true.shape[-2:]
    mask = torch.zeros(len(starts), H, W, dtype=torch.bool)
    for k, (e, t) in enumerate(starts):
        r, c = np.round(episodes[int(e)].gt.eef_px[int(t)]).astype(int)
        mask[k, max(0, r - half):r + half + 1, max(0, c - half):c + half + 1] = True
    se = ((dec - true) ** 2).mean(1)
    se_mean = ((mean - true) ** 2).mean(1)
    win = float(se[mask].mean()) if mask.any() else float("nan")
    base = float(se_mean[mask].mean()) if mask.any() else float("nan")
    return {"gripper_mse": win, "gripper_r2": 1.0 - win / base if base > 0 else float("nan"),
            "recon_mse": float(se.mean())}


def calibrate(run_dir: Path, base: str, variants: list[str], window: int, examples: dict,
              out_dir: Path | None = None) -> list[dict]:
    """One row per variant for one run (its own data, validation episodes and near-center split);
    each variant's figure examples (`run_decoder`'s) go into `examples` under "run / variant"."""
    from predroute.studies.rq1 import load_study_data
    from predroute.train import load_run
    from predroute.train.presets import load_config

    cfg = load_config(run_dir / "config.json")
    episodes, val_ids, near = load_study_data(cfg)
    model = load_run(run_dir).to("cpu")
    rows = []
    for name in variants:
        dec_cfg = dataclasses.replace(get_decoder_preset(base), horizon=cfg.horizon, **parse_variant(name))
        fit_ids, _ = decoder_episodes(val_ids, dec_cfg)
        t0 = time.process_time()
        decoder = fit_decoder_for(model, episodes, fit_ids, dec_cfg, "cpu")
        fit_s = time.process_time() - t0
        out = run_decoder(model, episodes, val_ids, near, dec_cfg, decoder=decoder, device="cpu")
        m = out["metrics"]["splits"]["all"]
        starts = np.stack([out["samples"]["episode"], out["samples"]["t"]], 1).astype(np.int64)
        grip = gripper_window_error(model, decoder, episodes, starts, window)
        row = {"run": run_dir.name, "variant": name, "interface": cfg.model.interface,
               "data": str(cfg.data) if cfg.data else f"tabletop:{cfg.data_suite}",
               "oracle_slope": m["oracle_change_slope"], "oracle_intercept": m["oracle_change_intercept"],
               "decoded_slope": m["decoded_change_slope"], "mse_copy": m["mse"]["copy"],
               "mse_oracle": m["mse"]["oracle"], "gap_closure": m["gap_closure"],
               "gap_closure_moving": m["gap_closure_moving"], **grip, "fit_cpu_s": fit_s,
               "n_eval": m["n"], "config": dataclasses.asdict(dec_cfg)}
        rows.append(row)
        examples[f"{run_dir.name} / {name}"] = out["examples"]
        print(format_row(row), flush=True)
        if out_dir is not None:  # each row is kept as soon as it is measured
            append_rows(out_dir, [row])
    return rows


def append_rows(out: Path, rows: list[dict]) -> list[dict]:
    """out/rows.json gains `rows`; returns every row it holds."""
    path = out / "rows.json"
    every = (json.loads(path.read_text()) if path.is_file() else []) + json_safe(rows)
    atomic_text(path, json.dumps(every, indent=1, allow_nan=False))
    return every


HEADER = ("| data | run | variant | oracle slope | intercept | MSE copy | MSE oracle | gripper MSE | gripper R^2 "
          "| recon MSE | fit CPU s |\n|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")


def format_row(r: dict) -> str:
    f = lambda x, p: "n/a" if x is None or not np.isfinite(x) else f"{x:.{p}f}"
    return (f"| {Path(r['data']).name} | {r['run']} | {r['variant']} | {f(r['oracle_slope'], 3)} | {f(r['oracle_intercept'], 4)} | "
            f"{f(r['mse_copy'], 5)} | {f(r['mse_oracle'], 5)} | {f(r['gripper_mse'], 5)} | "
            f"{f(r['gripper_r2'], 3)} | {f(r['recon_mse'], 5)} | {f(r['fit_cpu_s'], 0)} |")


def write_report(out: Path, rows: list[dict]) -> None:
    """out/table.md (every row) and out/results.json (rows, the commit, the thread count)."""
    from predroute.provenance import git_commit

    commit = git_commit() or ""
    dirty = commit.endswith("+dirty")
    commit = commit.removesuffix("+dirty")
    atomic_text(out / "table.md", HEADER + "\n" + "\n".join(format_row(r) for r in rows) + "\n")
    atomic_text(out / "results.json", json.dumps(json_safe(
        {"commit": commit, "dirty_worktree": dirty, "threads": torch.get_num_threads(),
         "command": "benchmarks/decoder_calibration.py", "rows": rows}), indent=1, allow_nan=False))


def spread_table(rows: list[dict], base: str = "cpu") -> str:
    """The oracle-change slope's spread over the decoder's own seed: one line per (run, decoder config
    apart from its seed) with the slope of every decoder seed, their mean and sample std; then per
    interface, over the groups that use the base preset's other settings, the pooled mean ± std of every
    fit, the mean within-run std and the std of the run means."""
    base_cfg = json_safe(dataclasses.asdict(get_decoder_preset(base)))
    groups: dict[tuple, dict] = {}
    for r in rows:
        cfg = {k: v for k, v in json_safe(r["config"]).items() if k not in ("seed", "horizon")}
        diff = ";".join(f"{k}={v}" for k, v in sorted(cfg.items()) if base_cfg.get(k) != v) or base
        g = groups.setdefault((r["run"], diff), {"interface": r["interface"], "slopes": {}})
        g["slopes"][int(r["config"]["seed"])] = r["oracle_slope"]
    seeds = sorted({s for g in groups.values() for s in g["slopes"]})
    f = lambda x: "" if x is None else f"{x:.3f}"
    lines = ["| run | decoder | " + " | ".join(f"seed {s}" for s in seeds) + " | mean | std |",
             "|---|---|" + "---:|" * (len(seeds) + 2)]
    for (run, diff), g in groups.items():
        v = np.array(list(g["slopes"].values()))
        lines.append(f"| {run} | {diff} | " + " | ".join(f(g["slopes"].get(s)) for s in seeds)
                     + f" | {v.mean():.3f} | {v.std(ddof=1) if len(v) > 1 else float('nan'):.3f} |")
    lines += ["", f"| interface ({base} decoder, runs with 2+ decoder seeds) | fits | mean ± std | "
                  "within-run std (mean) | std of run means |", "|---|---:|---:|---:|---:|"]
    for iface in sorted({g["interface"] for g in groups.values()}):
        runs = [np.array(list(g["slopes"].values())) for (_, diff), g in groups.items()
                if g["interface"] == iface and diff == base and len(g["slopes"]) > 1]
        if not runs:
            continue
        every = np.concatenate(runs)
        means = np.array([v.mean() for v in runs])
        between = f"{means.std(ddof=1):.3f}" if len(runs) > 1 else "n/a"
        lines.append(f"| {iface} ({len(runs)} runs) | {len(every)} | {every.mean():.3f} ± {every.std(ddof=1):.3f} | "
                     f"{np.mean([v.std(ddof=1) for v in runs]):.3f} | {between} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", type=Path, help="finished run directories (config.json, final/)")
    ap.add_argument("--base", default="cpu", help="decoder preset the variants override")
    ap.add_argument("--variants", default="cpu", help=f"comma-separated names of {sorted(VARIANTS)} or k=v;k=v")
    ap.add_argument("--window", type=int, default=5, help="half side of the gripper window in pixels")
    ap.add_argument("--out", type=Path, default=None,
                    help="folder: rows.json gains this call's rows; table.md, results.json and "
                         "decoded_<figure>.png are rewritten")
    ap.add_argument("--figure", default="frames", help="name of this call's figure of decoded frames")
    ap.add_argument("--spread", action="store_true",
                    help="write --out's spread.md from its rows.json: the slope over decoder seeds (no fitting)")
    args = ap.parse_args(argv)
    if args.spread:
        if args.out is None or not (args.out / "rows.json").is_file():
            raise SystemExit(f"--spread: expected --out DIR holding a rows.json, got {args.out}")
        text = spread_table(json.loads((args.out / "rows.json").read_text()), args.base)
        atomic_text(args.out / "spread.md", text)
        print(text)
        return
    from predroute.provenance import git_commit

    git_commit()  # read now, so the file written at the end names the code that ran
    print(HEADER, flush=True)
    examples: dict = {}
    for run in args.runs:
        calibrate(run, args.base, args.variants.split(","), args.window, examples, args.out)
    if args.out is None:
        return
    write_report(args.out, append_rows(args.out, []))
    if examples:
        from predroute.diagnostics.decoder import plot_decoded_forecasts

        plot_decoded_forecasts({k: {s: ex for s, ex in v.items() if s == "near"} or v for k, v in examples.items()},
                               args.out / f"decoded_{args.figure}.png")


if __name__ == "__main__":
    main()
