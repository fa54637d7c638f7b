"""Does `torch.compile` speed up a trained policy's inference on this CPU? (issue 14's fp32 lever)

    python benchmarks/policy_compile.py RUN_DIR [--batch 1 50] [--calls 6] [--dynamic]

For each batch size B: the first observation of B goal-suite episodes under `none` (tasks in turn, the
run's grasp rule), one warm-up call, then the CPU time (`time.process_time`, one thread) of `--calls`
calls of `PolicyRunner.act`, per sample, eagerly and with the prefix transformer (`run_prefix`) and
the action expert (`run_suffix`) under `torch.compile` (inductor; static shapes unless --dynamic).
Prints both side by side, the compile's own CPU time and the largest action difference. CPU time is
robust to other jobs on the machine only to first order: run it on an idle machine for figures to
quote.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from predroute.eval.protocol import episode_seed  # noqa: E402
from predroute.eval.tabletop import TabletopBatchEnv  # noqa: E402
from predroute.policies.runner import load_policy  # noqa: E402

torch.set_num_threads(1)


def observations(policy, batch: int, grasp: str) -> dict:
    env = TabletopBatchEnv("goal", "none", policy.image_size, policy.wrist, grasp=grasp)
    tasks, trials = np.arange(batch) % 10, np.arange(batch) // 10
    env.reset(tasks, trials, np.array([episode_seed(0, "goal", int(t), int(k)) for t, k in zip(tasks, trials, strict=True)]))
    return env.observe()


def per_sample_ms(policy, obs: dict, calls: int) -> tuple[float, np.ndarray]:
    policy.act(obs)  # warm-up (and, compiled, the compile itself)
    start = time.process_time()
    for _ in range(calls):
        actions = policy.act(obs)
    return (time.process_time() - start) / calls / len(obs["instruction"]) * 1e3, actions


def main() -> None:
    import json
    from pathlib import Path

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 50])
    ap.add_argument("--calls", type=int, default=6)
    ap.add_argument("--dynamic", action="store_true", help="compile for dynamic shapes (default: static)")
    args = ap.parse_args()
    grasp = json.loads((Path(args.run) / "config.json").read_text()).get("grasp", "strict")
    print(f"{args.run}: one thread, CPU ms per sample and action chunk, {args.calls} calls after one warm-up")
    print("| B | eager | compiled | speed-up | compile CPU s | max abs action difference |")
    print("|---:|---:|---:|---:|---:|---:|")
    for batch in args.batch:
        eager = load_policy(args.run)
        obs = observations(eager, batch, grasp)
        ms_eager, a_eager = per_sample_ms(eager, obs, args.calls)
        compiled = load_policy(args.run)
        model = compiled.model
        model.run_prefix = torch.compile(model.run_prefix, dynamic=args.dynamic)
        model.run_suffix = torch.compile(model.run_suffix, dynamic=args.dynamic)
        start = time.process_time()
        compiled.act(obs)
        compile_s = time.process_time() - start
        ms_compiled, a_compiled = per_sample_ms(compiled, obs, args.calls)
        print(f"| {batch} | {ms_eager:.2f} | {ms_compiled:.2f} | {ms_eager / ms_compiled:.2f}x | {compile_s:.1f} "
              f"| {np.abs(a_compiled - a_eager).max():.1e} |", flush=True)


if __name__ == "__main__":
    main()
