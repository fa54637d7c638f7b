"""Which levers move the `cpu` policy's closed-loop success (issue 13: "if 80% is out of reach, report
what it takes"), measured as learning curves side by side.

For each variant of the `cpu` policy preset it trains one policy (reusing a finished run, resuming a
killed one; every checkpoint kept), then evaluates its checkpoints closed loop on the unperturbed
tabletop suites with `predroute eval curve` (the same paired episodes for every variant and step) and
prints one table: success (%) against step and training minutes, variant by variant. It writes
`levers.json` (every point, the configs, the commit), `levers.md` and `levers.png` into --out; each run's own curve
is in OUT/runs/<variant>/curve/.

    OMP_NUM_THREADS=1 python benchmarks/policy_levers.py --out runs/levers --jobs 2 \
        --variants base aug4 dart005 --steps 8000 --every 1000 --trials 2

A variant is a name from VARIANTS; `base` is the `cpu` preset itself. NAME_initvision is variant NAME
with its vision tower started from --init-vision (a forecasting run's visual stream), so
`--variants base base_initvision --init-vision RUN` puts both curves in one table. Training time depends on the
load of the machine: the table gives minutes and seconds per step as the runs logged them.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

VARIANTS = {  # name -> (model fields, PolicyTrainConfig fields) changed from the cpu preset
    "base": ({}, {}),
    "aug4": ({}, {"augment_shift": 4}),  # DrQ random shift, +-4 px at 64x64
    "dart005": ({}, {"demo_noise": 0.05}),  # DART demonstrations (the expert still succeeds at 0.05)
    "lr1e-3": ({}, {"lr": 1e-3}),
    "nowrist": ({"wrist": False}, {}),  # main camera only: a shorter prefix, a faster step
    "demos50": ({}, {"demos_per_task": 50}),
    "history8": ({"state_history": 8}, {}),  # the state's change over the last 8 steps (= replan)
    "sincos": ({"vision_positions": "sincos"}, {}),  # fixed 2-D sine-cosine patch positions in the vision tower
    "res128": ({"image_size": 128, "patch_size": 16}, {"data_size": 128}),  # the paper preset's 128x128 cameras, same 8x8 grid
    "vision": ({"interface": "vision"}, {}),  # the forecasting variant beside the baseline
}


INIT_SUFFIX = "_initvision"


def split_variant(name: str) -> tuple[str, bool]:
    """"base_initvision" -> ("base", True); "aug4" -> ("aug4", False)."""
    return (name[: -len(INIT_SUFFIX)], True) if name.endswith(INIT_SUFFIX) else (name, False)


def variant_config(name: str, steps: int, seed: int, init_vision: str | None = None, preset: str = "cpu"):
    """The config of variant `name`; a NAME_initvision variant starts its tower from `init_vision`."""
    from predroute.train.presets import get_policy_preset

    name, uses_init = split_variant(name)
    init_vision = init_vision if uses_init else None
    model_kw, train_kw = VARIANTS[name]
    cfg = get_policy_preset(preset)
    keep = max(1, steps // cfg.checkpoint_every)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **model_kw), steps=steps, seed=seed,
                              keep_checkpoints=keep, num_threads=1, **train_kw)
    if init_vision is not None:
        cfg = dataclasses.replace(cfg, init_vision=str(Path(init_vision).resolve()))
    return cfg


def train_and_curve(name: str, steps: int, seed: int, root: str, every: int, trials: int,
                    init_vision: str | None, preset: str) -> dict:
    """Train one variant (or find it finished), then its learning curve (resumable evaluations)."""
    import torch

    from predroute.eval.curve import learning_curve
    from predroute.train.loop import read_metrics, train

    torch.set_num_threads(1)
    cfg = variant_config(name, steps, seed, init_vision, preset)
    run = Path(root) / "runs" / name
    train(cfg, run)
    curve = learning_curve(run.resolve(), trials=trials, every=every)  # one policy path however the run is reached
    log = read_metrics(run)
    s_per_step = log[-1]["time"] / log[-1]["step"] if log else None
    return {"variant": run.name, "steps": cfg.steps, "seed": seed, "s_per_step": s_per_step,
            "points": curve["points"], "config": dataclasses.asdict(cfg)}


def table(rows: list[dict]) -> str:
    steps = sorted({p["step"] for r in rows for p in r["points"]})
    head = "| variant | s/step | " + " | ".join(f"step {s}" for s in steps) + " |"
    lines = [head, "|---|---:|" + "---:|" * len(steps)]
    for r in rows:
        at = {p["step"]: p for p in r["points"]}
        cells = [f"{at[s]['mean']:.1f} ({at[s]['minutes']:.0f} min)" if s in at and at[s]["minutes"] is not None
                 else (f"{at[s]['mean']:.1f}" if s in at else "") for s in steps]
        lines.append(f"| {r['variant']} | {r['s_per_step']:.2f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path, trials: int) -> None:
    """Mean success against training step, one line per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for r in rows:
        ax.plot([p["step"] for p in r["points"]], [p["mean"] for p in r["points"]], marker="o", label=r["variant"])
    ax.set_xlabel("training step")
    ax.set_ylabel("unperturbed success (%)")
    ax.set_title(f"closed-loop success, four suites, {trials} trials per task")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    from predroute.io import save_figure

    save_figure(fig, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--variants", nargs="+", default=["base", "aug4"])
    ap.add_argument("--steps", type=int, default=8000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--every", type=int, default=1000, help="evaluate the checkpoints at multiples of this step")
    ap.add_argument("--trials", type=int, default=2, help="episodes per task at each checkpoint")
    ap.add_argument("--init-vision", default=None,
                    help="a forecasting run whose visual stream starts the NAME_initvision variants")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--preset", default="cpu", help="the preset the variants change (smoke: a quick check)")
    args = ap.parse_args()
    from predroute.provenance import git_commit

    git_commit()  # read now, so the file written at the end names the code that ran
    from predroute.errors import UserError
    from predroute.io import atomic_json, atomic_text
    from predroute.provenance import provenance
    from predroute.studies.workers import run_tasks

    unknown = [v for v in args.variants if split_variant(v)[0] not in VARIANTS]
    if unknown:
        raise SystemExit(f"--variants: unknown {unknown}; expected some of {sorted(VARIANTS)}, each optionally "
                         f"with {INIT_SUFFIX}")
    with_init = [v for v in args.variants if split_variant(v)[1]]
    if with_init and args.init_vision is None:
        raise SystemExit(f"--variants {' '.join(with_init)}: need --init-vision RUN (a forecasting run)")
    if args.init_vision is not None and not with_init:
        raise SystemExit(f"--init-vision: applies to NAME{INIT_SUFFIX} variants; none is in --variants")
    tasks = {v: (v, args.steps, args.seed, args.out, args.every, args.trials, args.init_vision, args.preset)
             for v in args.variants}
    try:
        rows = run_tasks(train_and_curve, tasks, args.jobs, label="lever runs", name=str)
    except UserError as err:
        raise SystemExit(f"policy_levers: {err}") from err
    text = table([rows[v] for v in args.variants])
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_json(out / "levers.json", {"rows": [rows[v] for v in args.variants],
                                      "provenance": provenance(variants={v: VARIANTS[split_variant(v)[0]]
                                                                         for v in args.variants},
                                                               init_vision=args.init_vision)},
                indent=1)
    plot([rows[v] for v in args.variants], out / "levers.png", args.trials)
    atomic_text(out / "levers.md", f"Unperturbed closed-loop success (%) of `{args.preset}` policy variants over the "
                f"four tabletop suites, {args.trials} trials per task (the same episodes everywhere), seed "
                f"{args.seed}; in brackets the training minutes at that step.\n\n{text}\n")


if __name__ == "__main__":
    main()
