"""Where a trained policy's closed-loop episodes fail (issue 13): did it grasp anything, the right
object, how close did the gripper come to the target, and where did it start to descend?

Rolls out trial k of every task of the given suites, one episode at a time through the same
`PolicyRunner` and paired episode seeds as `predroute eval policy` (so its successes are that
evaluation's), and reads the simulator's privileged state at every step: the body held, the stages
done, and the gripper's closest horizontal approach to the first stage's object. Prints one JSON line
per episode and a table per suite; writes `failures.json` and `failures.md` into --out.

The descent point is where the gripper first comes within 2 cm above the target's top before
anything is grasped: where the policy has decided the object is. Its horizontal distance to the
target is compared with a blind policy's, one that descends on the task's mean placement of the
target (`Task.means`) whatever the image shows: that blind error is the target's placement offset
(2 cm per axis in training). A descent error above the blind one means the policy localizes the
object worse than ignoring the image would. `--episodes train` starts from the scenes of the first
--trials training demonstrations of each task instead (`data generate`'s episode seeds), so the
two can be told apart: failing on scenes it trained on is not a generalization gap. The slope says
how much the descent point follows the object: least squares of (descent point - mean placement) on
(object - mean placement), both horizontal axes pooled. 1 is a policy that goes where the object is,
0 one that goes to the same place wherever the object is (blind, or guided by something else).

    OMP_NUM_THREADS=1 python benchmarks/policy_failures.py runs/policy-cpu-none --out runs/failures \
        --suites object spatial goal long --trials 1 [--episodes train]
    python benchmarks/policy_failures.py --plot descent.png runs/failures/failures.json [more failures.json]

--plot draws, from finished runs of this script, each episode's descent error against the blind one
(above the diagonal: farther off than a policy that ignores the image), and the descent point's
offset from the mean placement against the object's (on the diagonal: it follows the object).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

DESCENT = 0.02  # the descent starts when the gripper is this far above the target's top (metres)


def episode(policy, suite: str, task: int, trial: int, ep_seed: int, limit: int, grasp: str = "strict") -> dict:
    from predroute.data.tabletop import TabletopEnv

    env = TabletopEnv(suite, task, policy.image_size, policy.wrist, grasp=grasp)
    obs = env.reset(ep_seed)
    target = env.scene.goals[0].obj
    mean_xy = np.asarray(env.task.means[target], np.float64)
    offset = float(np.linalg.norm(env.world.centers()[target][:2] - mean_xy))
    descent = None  # (to the target, to its mean placement, the gripper's xy, the target's xy) when the descent starts
    held, closest, stages, t, chunk, success = set(), np.inf, 0, 0, [], False
    while t < limit and not success:
        if not chunk:
            batch = {"agentview": obs["agentview"][None], "state": obs["state"][None], "instruction": [obs["instruction"]],
                     "seed": np.array([ep_seed]), "t": np.array([t])}
            if policy.wrist:
                batch["wrist"] = obs["wrist"][None]
            if getattr(policy, "privileged", False):  # oracle perception (`--privileged True`): the simulator's bodies
                from predroute.policies.normalize import body_features

                batch["bodies"] = body_features(env.world.centers(), env.world.eef)[None]
            chunk = list(policy.act(batch)[0][:policy.replan])
        obs, _, success, _, info = env.step(chunk.pop(0))
        t += 1
        world = env.world
        if world.grasped >= 0:
            held.add(int(world.grasped))
        centre = world.centers()[target]
        closest = min(closest, float(np.linalg.norm(centre[:2] - world.eef[:2])))
        top = world.base[target][2] + world.bodies[target].height
        if descent is None and not held and world.eef[2] < top + DESCENT:
            descent = (float(np.linalg.norm(centre[:2] - world.eef[:2])), float(np.linalg.norm(mean_xy - world.eef[:2])),
                       world.eef[:2].tolist(), centre[:2].tolist())
        stages = max(stages, info["stages_done"])
    nan = float("nan")
    return {"suite": suite, "task": task, "trial": trial, "seed": int(ep_seed), "success": bool(success), "steps": t,
            "grasped_any": bool(held), "grasped_target": target in held, "grasped_other": bool(held - {target}),
            "closest_mm": closest * 1000, "stages_done": stages,
            "descent_mm": descent[0] * 1000 if descent else nan, "descent_to_mean_mm": descent[1] * 1000 if descent else nan,
            "offset_mm": offset * 1000, "mean_xy": mean_xy.tolist(),
            "descent_xy": descent[2] if descent else None, "target_xy": descent[3] if descent else None}


def _offsets(rows: list[dict]) -> np.ndarray:
    """(n, 4) per descended episode: target - mean placement (x, y), descent point - mean placement (x, y)."""
    rows = [r for r in rows if r.get("descent_xy") is not None]
    m = np.array([r["mean_xy"] for r in rows]).reshape(-1, 2)
    return np.concatenate([np.array([r["target_xy"] for r in rows]).reshape(-1, 2) - m,
                           np.array([r["descent_xy"] for r in rows]).reshape(-1, 2) - m], axis=1)


def _slope(v: np.ndarray) -> float:
    x, y = v[:, :2].ravel(), v[:, 2:].ravel()
    return float(x @ y / (x @ x)) if x @ x > 0 else float("nan")


def follow_slope(rows: list[dict]) -> float:
    """Least-squares slope of (descent point - mean placement) on (target - mean placement), both axes
    pooled, over the episodes that descended: 1 follows the object, 0 ignores where it is."""
    return _slope(_offsets(rows))


def follow_slope_ci(rows: list[dict], seed: int = 0):
    """`follow_slope` with its 95% bootstrap interval over episodes (`predroute.stats.bootstrap_ci`)."""
    from predroute.stats import bootstrap_ci

    v = _offsets(rows)
    if len(v) < 2:
        return follow_slope(rows), float("nan"), float("nan")
    return bootstrap_ci(v, statistic=_slope, n_boot=2000, seed=seed)


def summary(rows: list[dict], suites) -> str:
    lines = ["| suite | episodes | success | failures | grasped nothing | grasped another object | held the target, "
             "not done | closest approach, failures (median mm) | closest approach, successes (median mm) "
             "| descent point to the target (median mm) | a blind descent on the mean placement (median mm) "
             "| episodes descending farther off than blind | slope: descent point on object placement [95% CI] |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for suite in [*suites, "all"]:
        r = [x for x in rows if suite in ("all", x["suite"])]
        fail = [x for x in r if not x["success"]]
        ok = [x for x in r if x["success"]]
        med = (lambda xs, key="closest_mm": f"{np.nanmedian([x[key] for x in xs]):.1f}" if xs else "-")
        worse = sum(x["descent_mm"] > x["offset_mm"] for x in r)  # a NaN (never descended) counts as not
        lines.append(f"| {suite} | {len(r)} | {len(ok)} | {len(fail)} | {sum(not x['grasped_any'] for x in fail)} | "
                     f"{sum(x['grasped_other'] for x in fail)} | "
                     f"{sum(x['grasped_target'] and not x['grasped_other'] for x in fail)} | {med(fail)} | {med(ok)} | "
                     f"{med(r, 'descent_mm')} | {med(r, 'offset_mm')} | {worse} of {len(r)} | "
                     "{:.2f} [{:.2f}, {:.2f}] |".format(*follow_slope_ci(r)))
    return "\n".join(lines)


def plot_descent(files: list[str], path: str) -> None:
    """Per failures.json, two panels: the descent error against the blind descent's (successes marked),
    and the descent point's offset from the mean placement against the object's (both axes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from predroute.io import save_figure

    fig, axes = plt.subplots(2, len(files), figsize=(4.2 * len(files), 8), squeeze=False)
    for col, f in enumerate(files):
        doc = json.loads(Path(f).read_text())
        rows = [r for r in doc["episodes"] if np.isfinite(r["descent_mm"])]
        where = doc.get("episodes_from", "unseen")
        ax = axes[0, col]
        top = max([r["descent_mm"] for r in rows] + [r["offset_mm"] for r in rows] + [1.0]) * 1.05
        for ok, colour, label in ((False, "tab:red", "failure"), (True, "tab:green", "success")):
            sel = [r for r in rows if r["success"] == ok]
            ax.scatter([r["offset_mm"] for r in sel], [r["descent_mm"] for r in sel], s=14, c=colour, label=label)
        ax.plot([0, top], [0, top], "k--", lw=1, label="as far off as blind")
        worse = sum(r["descent_mm"] > r["offset_mm"] for r in rows)
        ax.set_title(f"{where} scenes: {worse} of {len(rows)} above", fontsize=10)
        ax.set_xlabel("blind descent on the mean placement: miss (mm)")
        ax.set_ylabel("policy's descent point: miss (mm)")
        ax.set(xlim=(0, top), ylim=(0, top))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax = axes[1, col]
        v = _offsets(rows) * 1000
        x, y = v[:, :2], v[:, 2:]
        for axis, colour in ((0, "tab:blue"), (1, "tab:orange")):
            ax.scatter(x[:, axis], y[:, axis], s=12, c=colour, label=f"{'xy'[axis]} axis")
        lim = max(np.abs(np.r_[x.ravel(), y.ravel(), 1.0]).max() * 1.05, 1.0)
        ax.plot([-lim, lim], [-lim, lim], "k--", lw=1, label="follows the object (slope 1)")
        ax.axhline(0, color="grey", lw=1, label="blind (slope 0)")
        ax.set_title(f"{where} scenes: slope {_slope(v):.2f}", fontsize=10)
        ax.set_xlabel("object placement - task mean (mm)")
        ax.set_ylabel("descent point - task mean (mm)")
        ax.set(xlim=(-lim, lim), ylim=(-lim, lim))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", nargs="?", help="a policy run directory (or RUN/checkpoints/step_N)")
    ap.add_argument("--out", help="folder for failures.json and failures.md")
    ap.add_argument("--plot", nargs="+", metavar=("PNG", "FAILURES_JSON"),
                    help="draw the descent figure PNG from finished failures.json files, and stop")
    ap.add_argument("--summarize", metavar="DIR", help="rewrite DIR/failures.md from DIR/failures.json, and stop")
    ap.add_argument("--suites", nargs="+", default=["object", "spatial", "goal", "long"])
    ap.add_argument("--trials", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed (as `eval policy --seed`)")
    ap.add_argument("--episodes", choices=("unseen", "train"), default="unseen",
                    help="unseen: the evaluation's paired scenes; train: the first training demonstrations' scenes")
    args = ap.parse_args()
    if args.plot:
        if len(args.plot) < 2:
            ap.error("--plot: expected an output PNG, then one or more failures.json files")
        plot_descent(args.plot[1:], args.plot[0])
        return
    if args.summarize:
        from predroute.io import atomic_text

        doc = json.loads((Path(args.summarize) / "failures.json").read_text())
        suites = list(dict.fromkeys(r["suite"] for r in doc["episodes"]))
        text = summary(doc["episodes"], suites)  # once: each row bootstraps its slope
        atomic_text(Path(args.summarize) / "failures.md", report(doc, text))
        print(text)
        return
    if not args.run or not args.out:
        ap.error("a policy run directory and --out are required (or --plot / --summarize)")
    import torch

    from predroute.data.tabletop import SUITES
    from predroute.eval.evaluate import trained_grasp
    from predroute.eval.protocol import episode_seed
    from predroute.eval.tabletop import BACKEND
    from predroute.io import atomic_json, atomic_text
    from predroute.policies.runner import load_policy
    from predroute.provenance import provenance

    torch.set_num_threads(1)
    started = provenance()  # the code that runs: read before the episodes, not when the file is written
    policy = load_policy(args.run)
    grasp = trained_grasp(args.run) or "strict"  # the episodes run under the rule the policy trained on
    if args.episodes == "train":
        sys.path.insert(0, str(Path(__file__).parent))
        from policy_open_loop import demo_seeds  # benchmarks/, next to this script

        from predroute.train.presets import load_config

        data_seed = load_config(Path(args.run) / "config.json").data_seed
    rows = []
    for suite in args.suites:
        tasks = len(SUITES[suite])
        train_seeds = demo_seeds(data_seed, suite, args.trials, tasks) if args.episodes == "train" else {}
        for task in range(tasks):
            for trial in range(args.trials):
                seed = train_seeds[task, trial] if train_seeds else episode_seed(args.seed, suite, task, trial)
                rows.append(episode(policy, suite, task, trial, seed, BACKEND.max_steps(suite), grasp))
                print(json.dumps(rows[-1]), flush=True)
    text = summary(rows, args.suites)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"run": str(args.run), "episodes_from": args.episodes, "trials": args.trials, "seed": args.seed, "grasp": grasp,
           "episodes": rows, "provenance": started}
    atomic_json(out / "failures.json", doc, indent=1)
    atomic_text(out / "failures.md", report(doc, text))


def report(doc: dict, text: str) -> str:
    """failures.md: what the episodes were, what the columns mean, the table."""
    n = int(doc.get("trials", 1 + max(r["trial"] for r in doc["episodes"])))
    which = (f"the scenes of training demonstrations 0..{n - 1} of every task" if doc.get("episodes_from") == "train"
             else f"trials 0..{n - 1} of every task, evaluation seed {doc.get('seed', 0)}")
    return (f"Closed-loop episodes of `{doc['run']}` ({which}), by how they failed. "
            f"'Closest approach' is the gripper's smallest horizontal distance to the first stage's object. "
            f"The descent point is where the gripper first comes within {DESCENT * 100:.0f} cm above that "
            f"object's top, before any grasp; a blind descent on the task's mean placement of the object "
            f"misses by the object's placement offset. The slope is that of (descent point - mean placement) "
            f"on (object - mean placement): 1 follows the object, 0 ignores it.\n\n{text}\n")


if __name__ == "__main__":
    main()
