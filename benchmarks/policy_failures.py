"""Where a trained policy's closed-loop episodes fail (issue 13): did it grasp anything, the right
object, and how close did the gripper come to the target?

Rolls out trial k of every task of the given suites, one episode at a time through the same
`PolicyRunner` and paired episode seeds as `predroute eval policy` (so its successes are that
evaluation's), and reads the simulator's privileged state at every step: the body held, the stages
done, and the gripper's closest horizontal approach to the first stage's object. Prints one JSON line
per episode and a table per suite; writes `failures.json` and `failures.md` into --out.

    OMP_NUM_THREADS=1 python benchmarks/policy_failures.py runs/policy-cpu-none --out runs/failures \
        --suites object spatial goal long --trials 1
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def episode(policy, suite: str, task: int, trial: int, seed: int, limit: int) -> dict:
    from predroute.data.tabletop import TabletopEnv
    from predroute.eval.protocol import episode_seed

    env = TabletopEnv(suite, task, policy.image_size, policy.wrist)
    ep_seed = episode_seed(seed, suite, task, trial)
    obs = env.reset(ep_seed)
    target = env.scene.goals[0].obj
    held, closest, stages, t, chunk, success = set(), np.inf, 0, 0, [], False
    while t < limit and not success:
        if not chunk:
            batch = {"agentview": obs["agentview"][None], "state": obs["state"][None], "instruction": [obs["instruction"]],
                     "seed": np.array([ep_seed]), "t": np.array([t])}
            if policy.wrist:
                batch["wrist"] = obs["wrist"][None]
            chunk = list(policy.act(batch)[0][:policy.replan])
        obs, _, success, _, info = env.step(chunk.pop(0))
        t += 1
        world = env.world
        if world.grasped >= 0:
            held.add(int(world.grasped))
        closest = min(closest, float(np.linalg.norm(world.centers()[target][:2] - world.eef[:2])))
        stages = max(stages, info["stages_done"])
    return {"suite": suite, "task": task, "trial": trial, "success": bool(success), "steps": t,
            "grasped_any": bool(held), "grasped_target": target in held, "grasped_other": bool(held - {target}),
            "closest_mm": closest * 1000, "stages_done": stages}


def summary(rows: list[dict], suites) -> str:
    lines = ["| suite | episodes | success | failures | grasped nothing | grasped another object | held the target, "
             "not done | closest approach, failures (median mm) | closest approach, successes (median mm) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for suite in [*suites, "all"]:
        r = [x for x in rows if suite in ("all", x["suite"])]
        fail = [x for x in r if not x["success"]]
        ok = [x for x in r if x["success"]]
        med = (lambda xs: f"{np.median([x['closest_mm'] for x in xs]):.1f}" if xs else "-")
        lines.append(f"| {suite} | {len(r)} | {len(ok)} | {len(fail)} | {sum(not x['grasped_any'] for x in fail)} | "
                     f"{sum(x['grasped_other'] for x in fail)} | "
                     f"{sum(x['grasped_target'] and not x['grasped_other'] for x in fail)} | {med(fail)} | {med(ok)} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="a policy run directory (or RUN/checkpoints/step_N)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--suites", nargs="+", default=["object", "spatial", "goal", "long"])
    ap.add_argument("--trials", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed (as `eval policy --seed`)")
    args = ap.parse_args()
    import torch

    from predroute.data.tabletop import SUITES
    from predroute.eval.tabletop import BACKEND
    from predroute.io import atomic_json, atomic_text
    from predroute.policies.runner import load_policy
    from predroute.provenance import provenance

    torch.set_num_threads(1)
    policy = load_policy(args.run)
    rows = []
    for suite in args.suites:
        for task in range(len(SUITES[suite])):
            for trial in range(args.trials):
                rows.append(episode(policy, suite, task, trial, args.seed, BACKEND.max_steps(suite)))
                print(json.dumps(rows[-1]), flush=True)
    text = summary(rows, args.suites)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_json(out / "failures.json", {"run": str(args.run), "episodes": rows, "provenance": provenance()}, indent=1)
    atomic_text(out / "failures.md", f"Closed-loop episodes of `{args.run}` (trials 0..{args.trials - 1} of every task, "
                f"evaluation seed {args.seed}), by how they failed. 'Closest approach' is the gripper's smallest "
                f"horizontal distance to the first stage's object.\n\n{text}\n")


if __name__ == "__main__":
    main()
