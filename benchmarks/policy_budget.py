"""Closed-loop success against training minutes, for policy runs trained and evaluated elsewhere (issue
13: "report the learning curve (success against training time) so the preset is chosen from it").

`benchmarks/policy_levers.py` trains its variants itself; this script only reads what other commands
wrote, so runs of any flags and schedules go into one figure:
- `--curve NAME=RUN`: the learning curve of RUN (`predroute eval curve RUN` wrote RUN/curve/curve.json),
  each checkpoint at its training minutes (recorded in the curve); RUN may also be a curve.json file itself
  (a copy committed under docs/results, the run no longer at hand);
- `--point NAME=EVAL@RUN` or `--point NAME=EVAL@MINUTES`: one evaluation (`predroute eval policy`'s output
  folder; its unperturbed cells), at RUN's final training minutes or at the minutes given (a run no
  longer at hand).

It prints a table and writes `budget.json` (every point, its source, the commit), `budget.md` and
`budget.png` (success against minutes) into --out.

    python benchmarks/policy_budget.py --out docs/results/policy_cpu/budget \\
        --curve blind=runs/blind --point cameras=runs/eval/cameras@runs/cameras
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def parse(spec: str, flag: str) -> tuple[str, str]:
    name, sep, rest = spec.partition("=")
    if not sep or not name or not rest:
        raise SystemExit(f"{flag} {spec!r}: expected NAME=...")
    return name, rest


def curve_points(name: str, run: Path) -> list[dict]:
    path = run if run.suffix == ".json" else run / "curve" / "curve.json"
    if not path.is_file():
        raise SystemExit(f"--curve {name}={run}: no {path} (run `predroute eval curve {run}` first)")
    curve = json.loads(path.read_text())
    if not isinstance(curve, dict) or not isinstance(curve.get("points"), list) or "trials" not in curve:
        raise SystemExit(f"--curve {name}: {path} is not a learning curve (expected 'trials' and a 'points' list)")
    return [{"minutes": p["minutes"], "step": p["step"], "success": p["mean"], "trials": curve["trials"],
             "source": str(path)} for p in curve["points"] if p["minutes"] is not None]


def final_minutes(run: Path) -> tuple[float, int]:
    from predroute.train.loop import read_metrics

    log = read_metrics(run)
    if not log:
        raise SystemExit(f"{run}: no metrics.jsonl records to read its training minutes from")
    return log[-1]["time"] / 60, log[-1]["step"]


def eval_point(name: str, spec: str) -> dict:
    folder, sep, at = spec.rpartition("@")
    if not sep:
        raise SystemExit(f"--point {name}={spec}: expected EVAL@RUN or EVAL@MINUTES")
    path = Path(folder) / "results.json"
    if not path.is_file():
        raise SystemExit(f"--point {name}: no {path} (the output folder of `predroute eval policy`)")
    results = json.loads(path.read_text())
    per_suite = {suite: cells["none"] for suite, cells in results["success"].items() if "none" in cells}
    if not per_suite:
        raise SystemExit(f"--point {name}: {path} has no unperturbed (none) cell")
    try:
        minutes, step = float(at), None
    except ValueError:
        minutes, step = final_minutes(Path(at))
    return {"minutes": minutes, "step": step, "success": sum(per_suite.values()) / len(per_suite),
            "trials": results["config"]["trials"], "per_suite": per_suite, "source": str(path),
            "commit": results.get("commit")}


def plot(series: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from predroute.io import save_figure

    fig, ax = plt.subplots(figsize=(9.0, 3.8))
    for name, points in series.items():
        points = sorted(points, key=lambda p: p["minutes"])
        ax.plot([p["minutes"] for p in points], [p["success"] for p in points], marker="o",
                linestyle="-" if len(points) > 1 else "none", label=name)
    ax.set_xlabel("training minutes (one core)")
    ax.set_ylabel("unperturbed success (%)")
    ax.set_title("closed-loop success against training time, four suites")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))  # off the points
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--curve", action="append", default=[], metavar="NAME=RUN")
    ap.add_argument("--point", action="append", default=[], metavar="NAME=EVAL@RUN|MINUTES")
    args = ap.parse_args(argv)
    if not args.curve and not args.point:
        raise SystemExit("policy_budget: give at least one --curve or --point")
    from predroute.io import atomic_json, atomic_text
    from predroute.provenance import provenance

    series: dict[str, list[dict]] = {}
    for spec in args.curve:
        name, run = parse(spec, "--curve")
        series.setdefault(name, []).extend(curve_points(name, Path(run)))
    for spec in args.point:
        name, rest = parse(spec, "--point")
        series.setdefault(name, []).append(eval_point(name, rest))
    lines = ["| run | training min | step | success % | trials per task |", "|---|---:|---:|---:|---:|"]
    for name, points in series.items():
        for p in sorted(points, key=lambda p: p["minutes"]):
            step = "" if p["step"] is None else p["step"]
            lines.append(f"| {name} | {p['minutes']:.1f} | {step} | {p['success']:.1f} | {p['trials']} |")
    text = "\n".join(lines)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_json(args.out / "budget.json", {"series": series, "provenance": provenance()}, indent=1)
    atomic_text(args.out / "budget.md", "Unperturbed closed-loop success (mean over the four tabletop suites) "
                f"against training minutes.\n\n{text}\n")
    plot(series, args.out / "budget.png")


if __name__ == "__main__":
    main()
