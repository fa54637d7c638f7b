"""Closed-loop rollout speed (issue 14 targets: the batched evaluator >= 5x the one-episode loop's
environment steps/s with the same policy, one thread; a full 24-cell, ten-trial evaluation of a `cpu`
policy in <= 15 minutes on two cores).

    python benchmarks/rollout.py [--run RUN_DIR] [--episodes 100] [--steps 120] [--suite object] [--policies run,run-bf16,run-int8]
    python benchmarks/rollout.py --full OUT [--run RUN_DIR] [--trials 10] [--jobs 2] [--precision bf16|int8]
    python benchmarks/rollout.py --lengths 24

Default mode: the same `episodes` episodes (tasks in turn, condition none; 100 is one cell of ten
trials, which is what `predroute eval policy` steps as one batch) rolled out once as one batch
(`eval.runner.rollout`, one policy call per replanning step for all live episodes) and once one
episode at a time through the same runner, each capped at `steps` steps; it prints environment steps/s
and the split of time between policy and environment. Policies: the scripted expert, `tiny-vit` (an
untrained 4 x 96 ViT from `predroute.models.vit` on the 64 x 64 main camera plus state, producing a
16-action chunk, replan 8: the cost shape of a `cpu` policy, standing in until one is trained) and,
with --run, a trained policy (`predroute.policies.load_policy`), `run` in fp32, `run-bf16` under
bfloat16 autocast (`eval policy --precision bf16`) and `run-int8` with its projections in int8
(`--precision int8`, `policies.quantize`). --full times a whole evaluation
(`predroute eval policy`) of tiny-vit or of RUN. --lengths measures the expert's longest episode per
suite under the six conditions (the basis of `eval.tabletop.EPISODE_LIMITS`).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from predroute.eval.protocol import episode_seed  # noqa: E402
from predroute.eval.runner import Timer, rollout  # noqa: E402
from predroute.eval.tabletop import CONDITIONS, ExpertPolicy, TabletopBatchEnv  # noqa: E402


class TinyViTPolicy:
    """An untrained ViT policy (main camera + state -> a chunk of 16 actions in [-1, 1]); fixed seed."""

    name, image_size, wrist, replan = "tiny-vit", 64, False, 8

    def __init__(self, horizon: int = 16, seed: int = 0):
        from predroute.models.vit import VisionTransformer

        torch.manual_seed(seed)
        self.horizon = horizon
        self.vit = VisionTransformer(64, 8, depth=4, width=96, heads=4).eval()
        self.head = torch.nn.Linear(96 + 7, horizon * 7)

    def reset(self, seeds: np.ndarray) -> None:
        pass

    @torch.no_grad()
    def act(self, obs: dict) -> np.ndarray:  # -> (L, 16, 7)
        x = torch.from_numpy(obs["agentview"]).permute(0, 3, 1, 2).float().div_(255)
        z = torch.cat([self.vit(x).mean(1), torch.from_numpy(obs["state"])], 1)
        return torch.tanh(self.head(z)).view(len(x), self.horizon, 7).numpy()


def tiny_vit(backend, env) -> TinyViTPolicy:
    """`make_policy` for --full (module level, so it pickles into the worker processes)."""
    return TinyViTPolicy()


RUN_PRECISIONS = {"run": "fp32", "run-bf16": "bf16", "run-int8": "int8"}


def make(name: str, run: str | None, env):
    if name == "expert":
        return ExpertPolicy(env)
    if name == "tiny-vit":
        return TinyViTPolicy()
    from predroute.policies import load_policy

    return load_policy(run, precision=RUN_PRECISIONS[name])


def measure(name: str, run: str | None, suite: str, episodes: int, steps: int) -> dict:
    size = {"expert": 128, "tiny-vit": 64}.get(name)
    policy0 = make(name, run, TabletopBatchEnv(suite, "none", 64))
    size, wrist = size or policy0.image_size, False if name in ("expert", "tiny-vit") else policy0.wrist
    tasks = [i % 10 for i in range(episodes)]
    trials = [i // 10 for i in range(episodes)]
    seeds = [episode_seed(0, suite, t, k) for t, k in zip(tasks, trials, strict=True)]
    out = {}
    for mode in ("batched", "loop"):
        timer, start, cpu = Timer(), time.perf_counter(), time.process_time()
        groups = [slice(0, episodes)] if mode == "batched" else [slice(i, i + 1) for i in range(episodes)]
        for g in groups:
            env = TabletopBatchEnv(suite, "none", size, wrist, max_steps=steps)
            policy = make(name, run, env) if name == "expert" else policy0
            rollout(env, policy, tasks[g], trials[g], seeds[g], timer=timer)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu
        out[mode] = {"steps_s": timer.steps / wall, "cpu_steps_s": timer.steps / cpu, "policy": timer.policy,
                     "env": timer.env, "policy_cpu": timer.policy_cpu, "env_cpu": timer.env_cpu, "wall": wall,
                     "cpu": cpu, "calls": timer.calls, "steps": timer.steps}
    return out


def lengths(per_task: int) -> None:
    """The expert's longest successful episode per suite over the six conditions (cap 2,000 steps, seeds
    50,000+)."""
    print(f"expert episode lengths: 10 tasks x {per_task} seeds x {len(CONDITIONS)} conditions per suite")
    for suite in ("object", "spatial", "goal", "long"):
        steps, wins = [], []
        for cond in CONDITIONS:
            env = TabletopBatchEnv(suite, cond, 16, max_steps=2000)
            tasks = [t for t in range(10) for _ in range(per_task)]
            seeds = [50_000 + i for i in range(len(tasks))]
            records, _ = rollout(env, ExpertPolicy(env), tasks, list(range(len(tasks))), seeds)
            steps += [r["steps"] for r in records]
            wins += [r["success"] for r in records]
        ok = [n for n, w in zip(steps, wins, strict=True) if w]  # a failure runs to the 2,000-step cap
        print(f"{suite:<8} episodes {len(steps):>5}  success {100 * np.mean(wins):5.1f}%  successful: mean "
              f"{np.mean(ok):6.1f}  p99 {np.percentile(ok, 99):6.1f}  longest {max(ok):>4d}  1.5x {1.5 * max(ok):6.0f}")


def full(out: str, run: str | None, trials: int, jobs: int, precision: str = "fp32") -> None:
    from predroute.eval.evaluate import evaluate, make_config

    if run:
        cfg = make_config(run, None, ("object", "spatial", "goal", "long"), CONDITIONS, trials, 0, None,
                          "tabletop", 0, 2, precision=precision)
        make_policy = None
    else:
        cfg = replace(make_config(None, "random", ("object", "spatial", "goal", "long"), CONDITIONS, trials, 0,
                                  None, "tabletop", 0, 2), policy="tiny-vit", image_size=64)
        make_policy = tiny_vit
    start = time.perf_counter()
    res = evaluate(cfg, Path(out), jobs, make_policy)
    wall = time.perf_counter() - start
    t = res["timing"]
    print(f"full evaluation of {cfg.policy} ({cfg.precision}): {res['episodes']} episodes, {t['env_steps']} env steps, "
          f"{wall:.0f} s wall with --jobs {jobs} (policy {t['policy_s']:.0f} s, env {t['env_s']:.0f} s summed over "
          f"workers); load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default=None, help="a trained policy's run directory (also benchmarked)")
    p.add_argument("--suite", default="object")
    p.add_argument("--episodes", type=int, default=100, help="episodes (tasks in turn) per mode; 100 = one cell")
    p.add_argument("--policies", default="expert,tiny-vit,run,run-bf16,run-int8",
                   help="which of expert, tiny-vit, run, run-bf16, run-int8 to measure")
    p.add_argument("--steps", type=int, default=120, help="episode cap for the speed runs")
    p.add_argument("--full", default=None, help="time a whole 24-cell evaluation into this folder instead")
    p.add_argument("--trials", type=int, default=10, help="--full: trials per task")
    p.add_argument("--jobs", type=int, default=2, help="--full: worker processes")
    p.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "int8"),
                   help="--full: the policy's precision")
    p.add_argument("--lengths", type=int, default=0, help="measure expert episode lengths (seeds per task)")
    args = p.parse_args()
    torch.set_num_threads(1)
    if args.lengths:
        return lengths(args.lengths)
    if args.full:
        return full(args.full, args.run, args.trials, args.jobs, args.precision)
    print(f"threads: 1 (torch {torch.get_num_threads()}, OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']})  suite "
          f"{args.suite}, condition none, {args.episodes} episodes capped at {args.steps} steps; load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print("steps/s: environment steps per wall second; cpu steps/s: per CPU second of this process (what a busy "
          "machine does not distort); policy / env: CPU seconds inside the policy and the environment")
    print(f"{'policy':<22}{'mode':<9}{'steps/s':>9}{'cpu st/s':>10}{'wall s':>8}{'cpu s':>7}{'policy s':>9}{'env s':>7}"
          f"{'calls':>7}{'speedup':>9}{'cpu spd':>8}")
    names = [n for n in args.policies.split(",") if n in ("expert", "tiny-vit") or (n in RUN_PRECISIONS and args.run)]
    for name in names:
        r = measure(name, args.run, args.suite, args.episodes, args.steps)
        label = f"{Path(args.run).name} {RUN_PRECISIONS[name]}" if name in RUN_PRECISIONS else name
        for mode in ("batched", "loop"):
            m = r[mode]
            speed = f"{r['batched']['steps_s'] / r['loop']['steps_s']:.1f}x" if mode == "batched" else ""
            cspeed = f"{r['batched']['cpu_steps_s'] / r['loop']['cpu_steps_s']:.1f}x" if mode == "batched" else ""
            print(f"{label:<22}{mode:<9}{m['steps_s']:>9.0f}{m['cpu_steps_s']:>10.0f}{m['wall']:>8.1f}{m['cpu']:>7.1f}"
                  f"{m['policy_cpu']:>9.1f}{m['env_cpu']:>7.1f}{m['calls']:>7d}{speed:>9}{cspeed:>8}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
