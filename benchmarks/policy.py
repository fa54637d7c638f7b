"""The VLA policy's cost (issue 13): train-step time and share of fp32 peak per interface, and the latency
of one action chunk at batch 1 and 64.

    OMP_NUM_THREADS=1 python benchmarks/policy.py [--preset cpu] [--steps 5] [--interfaces none,vision]

A step is the training loop's own (`predroute.train.loop.train_step`: forward, backward, fused AdamW,
EMA update) on a synthetic batch of the preset's shapes (random frames, instructions of 11 words).
FLOPs are the matrix products that `torch.utils.flop_counter.FlopCounterMode` counts in one step
(SDPA included); share of peak = FLOPs / median step time / the 2048^3 `torch.mm` rate of this thread.
Inference: `sample_actions` (prefix once, `num_steps` Euler steps of the expert), median of 5 calls.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from train_step import matmul_peak  # noqa: E402  (benchmarks/, next to this script)

from predroute.policies.model import INTERFACES, build_policy  # noqa: E402
from predroute.train.loop import train_step  # noqa: E402
from predroute.train.presets import get_policy_preset  # noqa: E402
from predroute.train.schedule import build_optimizer, build_scheduler  # noqa: E402


def synthetic_batch(cfg, batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    s, m = cfg.image_size, cfg
    frames = lambda: torch.from_numpy(rng.integers(0, 256, (batch, s, s, 3), dtype=np.uint8))  # noqa: E731
    tokens = np.zeros((batch, m.max_lang), np.int64)
    tokens[:, :11] = rng.integers(2, 40, (batch, 11))
    out = {"images": frames(), "tokens": torch.from_numpy(tokens),
           "state": torch.from_numpy(rng.uniform(-1, 1, (batch, m.state_dim)).astype(np.float32)),
           "actions": torch.from_numpy(rng.uniform(-1, 1, (batch, m.action_horizon, m.action_dim)).astype(np.float32))}
    if m.wrist:
        out["wrist"] = frames()
    if m.forecasts:
        out["future"] = frames()
    return out


def step_cost(train_cfg, steps: int) -> dict:
    model = build_policy(train_cfg.model, seed=0)
    opt = build_optimizer(model, train_cfg)
    sched = build_scheduler(opt, train_cfg)
    batch = synthetic_batch(train_cfg.model, train_cfg.batch_size)
    train_step(model, model, opt, sched, batch)  # warm-up
    with FlopCounterMode(display=False) as counter:
        train_step(model, model, opt, sched, batch)
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        train_step(model, model, opt, sched, batch)
        times.append(time.perf_counter() - t)
    return {"s": float(np.median(times)), "gflop": counter.get_total_flops() / 1e9,
            "params": sum(p.numel() for p in model.parameters() if p.requires_grad) / 1e6}


def chunk_latency(model_cfg, batch: int, repeats: int = 5) -> float:
    model = build_policy(model_cfg, seed=0).eval()
    b = synthetic_batch(model_cfg, batch)
    noise = torch.randn(batch, model_cfg.action_horizon, model_cfg.action_dim)
    model.sample_actions(b["images"], b["tokens"], b["state"], noise, b.get("wrist"))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        model.sample_actions(b["images"], b["tokens"], b["state"], noise, b.get("wrist"))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--interfaces", default=",".join(INTERFACES))
    args = p.parse_args()
    torch.set_num_threads(1)
    base = get_policy_preset(args.preset)
    peak = matmul_peak()
    print(f"threads: {torch.get_num_threads()}  preset: {args.preset}  batch: {base.batch_size}  "
          f"load average: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores  matmul peak: {peak:.0f} GFLOP/s")
    print(f"{'interface':<16}{'params M':>9}{'s/step':>9}{'GFLOP':>8}{'GFLOP/s':>9}{'% peak':>8}")
    for name in args.interfaces.split(","):
        cfg = dataclasses.replace(base, model=dataclasses.replace(base.model, interface=name))
        r = step_cost(cfg, args.steps)
        rate = r["gflop"] / r["s"]
        print(f"{name:<16}{r['params']:>9.2f}{r['s']:>9.3f}{r['gflop']:>8.1f}{rate:>9.1f}{100 * rate / peak:>7.1f}%")
    for batch in (1, 64):
        print(f"one action chunk ({base.model.num_steps} Euler steps), batch {batch}: "
              f"{1000 * chunk_latency(base.model, batch):.1f} ms")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
