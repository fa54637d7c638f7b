"""Inference-time knobs of a trained policy, side by side on the same closed-loop episodes (issue 13:
which levers move success without training again?).

Each setting evaluates the same policy weights on the unperturbed tabletop suites with the same
paired episodes (`predroute eval policy --conditions none`), changing only how actions are sampled:

- `replan=K`: actions of each chunk executed before the policy is asked again (default: the policy's);
- `noise=S`: the flow's initial noise multiplied by S (1: pi0's standard normal; 0: the deterministic
  flow from zero, the "temperature 0" sample);
- `steps=N`: Euler steps of the flow (default: the policy's, 10);
- `cameras=off`: every camera token masked out (as keys and in the rotary count, as `--camera-dropout`
  masks them in training): the policy without its images, beside the policy with them.

Settings are comma-joined, e.g. `replan=4,noise=0`; `base` is the policy as trained. Each setting's
evaluation is in OUT/<setting>/ and is resumed (finished episodes are never rerun); the table goes
to OUT/inference.md and OUT/inference.json (with the commit).

    OMP_NUM_THREADS=1 python benchmarks/policy_inference.py RUN --settings base noise=0 replan=4 \\
        --trials 2 --out runs/inference
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
from functools import partial  # noqa: E402
from pathlib import Path  # noqa: E402


def on_off(value: str) -> bool:
    if value not in ("on", "off"):
        raise ValueError(value)
    return value == "on"


on_off.__name__ = "switch (on or off)"
KNOBS = {"replan": int, "noise": float, "steps": int, "cameras": on_off}


def parse_setting(text: str) -> dict:
    """"replan=4,noise=0" -> {"replan": 4, "noise": 0.0}; "base" -> {}."""
    if text == "base":
        return {}
    out = {}
    for part in text.split(","):
        key, _, value = part.partition("=")
        if key not in KNOBS or not value:
            raise SystemExit(f"--settings {text}: expected base or KNOB=VALUE[,KNOB=VALUE] with KNOB one of "
                             f"{', '.join(KNOBS)}")
        try:
            out[key] = KNOBS[key](value)
        except ValueError:
            raise SystemExit(f"--settings {text}: {key}={value} is not a {KNOBS[key].__name__}") from None
    return out


def make_policy(run: str, knobs: dict, backend, env):
    """`evaluate`'s policy factory (module level, so it pickles into --jobs workers)."""
    from predroute.policies.runner import load_policy

    return load_policy(run, replan=knobs.get("replan"), num_steps=knobs.get("steps"),
                       noise_scale=knobs.get("noise", 1.0), cameras=knobs.get("cameras", True))


def main() -> None:
    from predroute.eval.evaluate import evaluate, make_config
    from predroute.io import atomic_text, json_safe
    from predroute.provenance import git_commit

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="a policy run directory, or RUN/checkpoints/step_N")
    p.add_argument("--settings", nargs="+", default=["base", "noise=0", "replan=4"])
    p.add_argument("--suites", default="object,spatial,goal,long")
    p.add_argument("--trials", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", default="tabletop", help="tabletop, or tabletop-centring for a policy trained "
                   "on centring demonstrations (`--grasp centring`)")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--out", required=True)
    args = p.parse_args()

    git_commit()  # read now, so the file written at the end names the code that ran
    settings = {s: parse_setting(s) for s in args.settings}
    root = Path(args.out)
    rows = {}
    for name, knobs in settings.items():
        runner = make_policy(args.run, knobs, None, None)  # what the environment renders for it (cameras off: no wrist)
        cfg = make_config(args.run, None, (args.suites,), ("none",), args.trials, args.seed, knobs.get("replan"),
                          args.backend, 0, 0, needs=(runner.image_size, runner.wrist))
        result = evaluate(cfg, root / name.replace(",", "_").replace("=", ""), args.jobs,
                          partial(make_policy, args.run, knobs))
        per_suite = {s: result["success"][s]["none"] for s in result["success"]}
        rows[name] = {"knobs": knobs, "per_suite": per_suite, "mean": sum(per_suite.values()) / len(per_suite),
                      "env_steps": result["timing"]["env_steps"]}
    suites = list(next(iter(rows.values()))["per_suite"])
    lines = [f"Closed-loop success (%) of {args.run}, unperturbed, {args.trials} trials per task, evaluation "
             f"seed {args.seed}, backend {args.backend}: the same episodes under every setting.", "",
             "| setting | " + " | ".join(suites) + " | mean | env steps |",
             "|---|" + "---:|" * (len(suites) + 2)]
    lines += [f"| {name} | " + " | ".join(f"{r['per_suite'][s]:.1f}" for s in suites)
              + f" | {r['mean']:.1f} | {r['env_steps']} |" for name, r in rows.items()]
    atomic_text(root / "inference.md", "\n".join(lines) + "\n")
    atomic_text(root / "inference.json", json.dumps(json_safe(
        {"run": args.run, "commit": git_commit(), "trials": args.trials, "seed": args.seed,
         "backend": args.backend, "settings": rows}),
        indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
