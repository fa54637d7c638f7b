"""How precisely must a policy localize the objects on these scenes? (issue 13)

The scripted expert is evaluated closed loop, through `predroute eval policy`, planning from body
positions that are wrong by a fixed per-episode Gaussian error of each size (`--policy expert:METRES`,
per axis, every body its own draw; the same directions at every size, and the same episodes, so the
sizes are paired), and once from every body's task mean (`--policy expert:blind`: a policy that ignores
the images and replays the mean scene's plan). Everything else about the expert is as in the
demonstrations: its speed, jitter, noise and its retries of a missed grasp. Success against the error
is the localization a policy needs, an upper bound on what a policy with that error reaches (its
control is perfect); the error at which it crosses 80% is the issue's target read as a precision.

    python benchmarks/expert_precision.py --out runs/precision [--errors 0 2.5 5 7.5 10 15 20 30]
        [--suites object spatial goal long] [--trials 10] [--seed 0] [--conditions none]
    python benchmarks/expert_precision.py --summarize runs/precision [--plot precision.png]
    MUJOCO_GL=egl python benchmarks/expert_precision.py --out runs/precision_libero --backend libero \
        --suites libero_object --trials 3 --batch 5 --errors 0 5 10 15 20 30

On real LIBERO scenes (`--backend libero`, the `predroute[libero]` extra) the expert is the one that
collected the LIBERO-layout demonstrations (`LiberoExpert`, grasp point jittered by up to 8 mm): its
belief error moves where it grasps the target and where it drops it; there is no blind row.

Each size is one evaluation folder OUT/<label> (resumable: rerunning skips finished episodes);
OUT/precision.json and OUT/precision.md collect them, errors in millimetres.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ERRORS_MM = (0.0, 2.5, 5.0, 7.5, 10.0, 15.0, 20.0, 30.0)


def label(error_mm: float | str) -> str:
    return "blind" if error_mm == "blind" else f"err_{float(error_mm):05.1f}mm"


def run(out: Path, errors_mm, suites, trials: int, seed: int, conditions, backend: str = "tabletop",
        batch: int = 0) -> None:
    from predroute.eval.evaluate import evaluate_policy

    for e in [*errors_mm] + (["blind"] if backend.startswith("tabletop") else []):
        spec = "expert:blind" if e == "blind" else f"expert:{float(e) / 1000:g}"
        print(f"--policy {spec}", flush=True)
        evaluate_policy(policy=spec, suites=tuple(suites), conditions=tuple(conditions), trials=trials, seed=seed,
                        out=str(out / label(e)), videos=0, backend=backend, batch=batch)


def crossing(errors: list[float], success: list[float], level: float = 80.0) -> float | None:
    """The smallest error (linear interpolation between measured sizes) at which success falls below
    `level`; None if it never does over the measured range."""
    for i in range(len(errors) - 1):
        (e0, s0), (e1, s1) = (errors[i], success[i]), (errors[i + 1], success[i + 1])
        if s0 >= level > s1:
            return e0 + (e1 - e0) * (s0 - level) / (s0 - s1)
    return None if not success or success[0] >= level else errors[0]


def summarize(out: Path) -> dict:
    from predroute.eval.baselines import scripted
    from predroute.io import atomic_json, atomic_text
    from predroute.provenance import git_commit

    rows = []
    for folder in sorted(out.iterdir()):
        path = folder / "results.json"
        if not path.exists():
            continue
        r = json.loads(path.read_text())
        belief = scripted(r["policy"])[1]  # None for the plain expert
        error = "blind" if belief == "blind" else 1000 * (belief or 0.0)
        for cond in r["config"]["conditions"]:
            cells = {s: r["cells"][s][cond] for s in r["config"]["suites"]}
            mean = float(np.mean([c["estimate"] for c in cells.values()]))
            rows.append({"error_mm": error, "condition": cond, "cells": cells, "mean": mean,
                         "backend": r["config"]["backend"],
                         "trials": r["config"]["trials"], "seed": r["config"]["seed"], "commit": r["commit"]})
    if not rows:
        raise SystemExit(f"{out}: no evaluation folders with a results.json (run without --summarize first)")
    measured = sorted((r for r in rows if r["error_mm"] != "blind"), key=lambda r: (r["condition"], r["error_mm"]))
    blind = [r for r in rows if r["error_mm"] == "blind"]
    suites = list(rows[0]["cells"])
    result = {"rows": measured + blind, "suites": suites, "commit": git_commit(), "crossing_80_mm": {}}
    lines = ["| belief error (mm, per axis) | condition | " + " | ".join(suites) + " | mean |",
             "|---|---|" + "---:|" * (len(suites) + 1)]
    for r in measured + blind:
        cells = " | ".join(f"{c['estimate']:.1f} [{c['low']:.1f}, {c['high']:.1f}]" for c in r["cells"].values())
        name = "blind (task means)" if r["error_mm"] == "blind" else f"{r['error_mm']:g}"
        lines.append(f"| {name} | {r['condition']} | {cells} | {r['mean']:.1f} |")
    for cond in dict.fromkeys(r["condition"] for r in measured):
        sub = [r for r in measured if r["condition"] == cond]
        cross = crossing([r["error_mm"] for r in sub], [r["mean"] for r in sub])
        result["crossing_80_mm"][cond] = cross
        lines.append("")
        lines.append(f"Condition {cond}: the mean over suites falls below 80% at a belief error of "
                     + (f"{cross:.1f} mm per axis (linear interpolation)." if cross is not None else
                        "no measured size."))
    lines.append("")
    lines.append(f"Success (%) of the scripted expert planning from wrong positions, 95% episode-bootstrap "
                 f"intervals; backend {rows[0]['backend']}, {rows[0]['trials']} trials per task, evaluation seed "
                 f"{rows[0]['seed']}; "
                 f"`benchmarks/expert_precision.py`, commit {result['commit']}.")
    atomic_json(out / "precision.json", result)
    atomic_text(out / "precision.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return result


def plot(results: list[dict], path: Path, marks: dict[str, float] | None = None, suites=None) -> None:
    """Success against the belief error: every suite (or those in `suites`) of every summarized folder
    (later folders dashed), each folder's mean over all its suites when it has several, blind rows
    dotted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from predroute.io import save_figure

    fig, ax = plt.subplots(figsize=(6.6, 4.4))
    colour = 0
    for n, result in enumerate(results):
        rows = [r for r in result["rows"] if r["error_mm"] != "blind" and r["condition"] == "none"]
        blind = {r["condition"]: r for r in result["rows"] if r["error_mm"] == "blind"}.get("none")
        errors = [r["error_mm"] for r in rows]
        backend = rows[0]["backend"] if rows else "tabletop"
        for suite in result["suites"]:
            if suites and suite not in suites:
                continue
            est = np.array([r["cells"][suite]["estimate"] for r in rows])
            low = np.array([r["cells"][suite]["low"] for r in rows])
            high = np.array([r["cells"][suite]["high"] for r in rows])
            ax.errorbar(errors, est, yerr=[est - low, high - est], color=f"C{colour}", marker="o", ms=3, capsize=2,
                        lw=1, ls="-" if n == 0 else "--", label=f"{backend}: {suite}")
            if blind:
                ax.axhline(blind["cells"][suite]["estimate"], color=f"C{colour}", ls=":", lw=1)
            colour += 1
        if len(result["suites"]) > 1:
            ax.plot(errors, [r["mean"] for r in rows], color="k" if n == 0 else "grey", lw=2,
                    ls="-" if n == 0 else "--", label=f"{backend}: mean of {len(result['suites'])} suites")
        if blind:
            ax.axhline(blind["mean"], color="k" if n == 0 else "grey", ls=":", lw=1.5,
                       label=f"{backend}: blind mean (dotted: task means)")
    ax.axhline(80, color="grey", ls="--", lw=1)
    for name, mm in (marks or {}).items():
        ax.axvline(mm, color="grey", lw=1, ls="-.")
        ax.text(mm, 3, f" {name}", rotation=90, va="bottom", fontsize=7, color="grey")
    ax.set_xlabel("belief error (mm, standard deviation per axis)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 102)
    ax.set_title("Scripted expert planning from wrong positions (unperturbed)", fontsize=10)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path, dpi=130)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="output folder (one evaluation folder per belief error)")
    ap.add_argument("--errors", type=float, nargs="+", default=list(ERRORS_MM), help="belief errors, mm per axis")
    ap.add_argument("--suites", nargs="+", default=["object", "spatial", "goal", "long"])
    ap.add_argument("--conditions", nargs="+", default=["none"])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", default="tabletop", help="tabletop, or libero (the predroute[libero] extra)")
    ap.add_argument("--batch", type=int, default=0, help="episodes stepped together (LIBERO: at most 8)")
    ap.add_argument("--summarize", type=Path, nargs="+",
                    help="collect finished --out folders into tables (and, with --plot, one figure)")
    ap.add_argument("--plot", type=Path, help="with --summarize: draw success against the error")
    ap.add_argument("--plot-suites", nargs="+", help="with --plot: draw only these suites (means stay)")
    ap.add_argument("--mark", nargs=2, action="append", metavar=("NAME", "MM"), default=[],
                    help="with --plot: a vertical line at MM labelled NAME (e.g. a probe's held-out error)")
    args = ap.parse_args(argv)
    from predroute.provenance import git_commit

    git_commit()  # read now, so the file written at the end names the code that ran
    if args.summarize is None and args.out is None:
        ap.error("give --out (run) or --summarize (collect)")
    if any(e < 0 for e in args.errors):
        ap.error(f"--errors: expected millimetres >= 0, got {args.errors}")
    if args.summarize is None:
        run(args.out, sorted(set(args.errors)), args.suites, args.trials, args.seed, args.conditions, args.backend,
            args.batch)
        args.summarize = [args.out]
    results = [summarize(folder) for folder in args.summarize]
    if args.plot:
        plot(results, args.plot, {name: float(mm) for name, mm in args.mark}, args.plot_suites)


if __name__ == "__main__":
    main()
