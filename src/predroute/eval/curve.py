"""`predroute eval curve RUN`: closed-loop success against training time, one point per checkpoint (issue 13).

A preset's length should be read off such a curve, not guessed. Every checkpoint the run kept
(`RUN/checkpoints/step_N`, see `--keep-checkpoints` of `predroute train policy`) and its final weights
are evaluated on the unperturbed suites with the same paired episodes (`predroute eval policy` in
`OUT/step_N/`, resumable like any evaluation); the training time of a step is read from the run's
`metrics.jsonl`. Writes `curve.json`, `curve.md` and `curve.png` (mean and per-suite success against
training minutes).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import tyro

from predroute.errors import UserError
from predroute.io import atomic_text, json_safe, save_figure


def checkpoints(run: Path, every: int = 1) -> list[tuple[int, Path]]:
    """(step, directory) of every kept checkpoint whose step is a multiple of `every`, and of the final
    weights (at the config's last step)."""
    from predroute.train import checkpoint as ckpt
    from predroute.train.presets import load_config

    found = [(ckpt.checkpoint_step(p), p) for p in ckpt.list_checkpoints(run)]
    found = [(step, p) for step, p in found if step % every == 0]
    if ckpt.final_weights(run).is_file():
        found.append((load_config(run / "config.json").steps, run))
    if not found:
        raise UserError(f"{run}: no checkpoints and no final weights yet (expected a policy run directory)")
    return found


def step_minutes(run: Path) -> dict[int, float]:
    """step -> training minutes so far, from the run's metrics.jsonl."""
    from predroute.train.loop import read_metrics

    out = {}
    for record in read_metrics(run):
        try:
            out[record["step"]] = float(record["time"]) / 60
        except (KeyError, TypeError, ValueError):
            continue
    return out


def learning_curve(run: Annotated[Path, tyro.conf.Positional], trials: int = 2,
                   suites: tuple[str, ...] = ("object", "spatial", "goal", "long"), seed: int = 0,
                   out: Path | None = None, jobs: int = 1, replan: int | None = None, every: int = 1,
                   precision: str = "fp32") -> dict:
    """Closed-loop success on the unperturbed suites against training time, for every kept checkpoint.

    Args:
        run: a policy run directory (finished or still training).
        trials: episodes per task at each checkpoint (paired: the same episodes at every checkpoint).
        suites: suites evaluated.
        seed: evaluation seed.
        out: output folder (default RUN/curve); each checkpoint's evaluation lives in OUT/step_N.
        jobs: cells run at a time, in one-thread worker processes.
        replan: actions of each chunk executed before the policy is asked again (default: the policy's).
        every: evaluate only the checkpoints whose step is a multiple of this (and the final weights).
        precision: the policy's inference precision (fp32; bf16 autocast or int8: faster, not bit for bit).
    """
    return write_curve(Path(run), trials, suites, seed, out, jobs, replan, every, precision)


def write_curve(run: Path, trials: int = 2, suites: tuple[str, ...] = ("object", "spatial", "goal", "long"),
                seed: int = 0, out: Path | None = None, jobs: int = 1, replan: int | None = None, every: int = 1,
                precision: str = "fp32", policy_for: Callable[[Path], Callable] | None = None) -> dict:
    """`learning_curve`'s work. `policy_for(checkpoint)`: the `make_policy` factory handed to `evaluate`
    for that checkpoint (a policy the evaluator cannot build from the run alone, such as an oracle's), or
    None for the run's own policy."""
    from predroute.eval.evaluate import evaluate, make_config, trained_grasp
    from predroute.eval.tabletop import backend_name
    from predroute.provenance import git_commit

    if every < 1:
        raise UserError(f"--every: expected a positive number of steps, got {every}")
    root = Path(out) if out is not None else run / "curve"
    minutes = step_minutes(run)
    points = []
    for step, where in checkpoints(run, every):
        backend = backend_name(trained_grasp(where) or "strict")  # the grasp rule it trained under
        cfg = make_config(str(where), None, suites, ("none",), trials, seed, replan, backend, 0, 0,
                          precision=precision)
        make_policy = None if policy_for is None else policy_for(where)
        result = evaluate(cfg, root / f"step_{step:07d}", jobs, make_policy=make_policy)
        per_suite = {s: result["success"][s]["none"] for s in result["success"]}  # percent
        points.append({"step": step, "minutes": minutes.get(step), "per_suite": per_suite,
                       "mean": sum(per_suite.values()) / len(per_suite)})
    summary = {"run": str(run), "commit": git_commit(), "trials": trials, "seed": seed, "suites": list(suites),
               "precision": precision, "points": points}
    atomic_text(root / "curve.json", json.dumps(json_safe(summary), indent=1, allow_nan=False) + "\n")
    atomic_text(root / "curve.md", _table(points, suites, trials, precision))
    _plot(points, suites, root / "curve.png", run.name)
    print((root / "curve.md").read_text())
    return summary


def _table(points: list[dict], suites, trials: int, precision: str = "fp32") -> str:
    head = "| step | train min | " + " | ".join(suites) + " | mean |\n|---:|---:|" + "---:|" * (len(suites) + 1)
    rows = [f"| {p['step']} | {_minutes(p)} | "
            + " | ".join(f"{p['per_suite'][s]:.0f}" for s in suites) + f" | {p['mean']:.1f} |"
            for p in points]
    inference = {"fp32": "", "bf16": "; policy inference in bf16 autocast"}.get(precision, f"; policy inference in {precision}")
    return (f"Unperturbed closed-loop success (%), {trials} trials per task, the same episodes at every "
            "checkpoint" + inference + ".\n\n" + head + "\n" + "\n".join(rows) + "\n")


def _minutes(point: dict) -> str:
    return "" if point["minutes"] is None else f"{point['minutes']:.1f}"


def _plot(points: list[dict], suites, path: Path, name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [p["minutes"] if p["minutes"] is not None else p["step"] for p in points]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for s in suites:
        ax.plot(x, [p["per_suite"][s] for p in points], marker=".", alpha=0.6, label=s)
    ax.plot(x, [p["mean"] for p in points], marker="o", color="k", lw=2, label="mean")
    ax.set_xlabel("training minutes" if all(p["minutes"] is not None for p in points) else "step")
    ax.set_ylabel("success (%)")
    ax.set_ylim(-2, 102)
    ax.set_title(f"{name}: unperturbed success during training")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
