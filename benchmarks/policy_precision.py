"""A policy's inference in fp32, bf16 autocast and int8 side by side (issue 14's speed levers): CPU time
per sample of one action chunk, and how far each precision's actions are from fp32's.

    OMP_NUM_THREADS=1 python benchmarks/policy_precision.py [--run RUN] [--batch 1 64 100] [--repeats 3]

Without --run: the `cpu` preset's vision-interface policy at initialization, its weights moved by
N(0, 0.02) noise (at initialization many maps are zero, which quantizes exactly and would flatter
int8), on synthetic inputs (`benchmarks/policy.py`'s batch). With --run: that trained policy. Times
are CPU seconds of this process (`time.process_time`), one thread, after one warm-up call (int8's
first call also compiles its kernels). Deviation: |a - a_fp32| over all normalized action entries,
the same noise for every precision. The header names the CPU's int8 and bf16 dot-product units:
without VNNI the int8 products are slower, without AVX512-BF16 / AMX bf16 is emulated (many times
slower than fp32).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from policy import synthetic_batch  # noqa: E402  (benchmarks/, next to this script)

from predroute.policies.model import build_policy  # noqa: E402
from predroute.policies.quantize import quantized  # noqa: E402
from predroute.train.presets import get_policy_preset  # noqa: E402

PRECISIONS = ("fp32", "bf16", "int8")


def policy(run: str | None):
    if run:
        from predroute.policies.runner import load_model

        return load_model(run)[0]
    cfg = dataclasses.replace(get_policy_preset("cpu").model, interface="vision")
    model = build_policy(cfg, seed=0).eval()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.02)
    return model


def chunk(model, b: dict, noise, precision: str) -> torch.Tensor:
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        return model.sample_actions(b["images"], b["tokens"], b["state"], noise, b.get("wrist")).float()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default=None, help="a trained policy run (default: the cpu preset, perturbed init)")
    p.add_argument("--batch", type=int, nargs="+", default=[1, 64, 100])
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(1)
    caps = torch.cpu.get_capabilities()
    units = {k: bool(caps.get(k)) for k in ("avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8")}
    print(f"CPU: {caps.get('cpu_name') or 'unknown'}, torch capability {torch.backends.cpu.get_cpu_capability()}, "
          + ", ".join(f"{k}={v}" for k, v in units.items()) + f", threads={torch.get_num_threads()}, "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    fp32 = policy(args.run)
    models = {"fp32": fp32, "bf16": fp32, "int8": quantized(fp32)}
    print(f"policy: {args.run or 'cpu preset, vision interface, perturbed initialization'}")
    print(f"{'batch':>6}{'precision':>11}{'CPU ms/sample':>15}{'vs fp32':>9}{'max |da|':>10}{'mean |da|':>11}")
    for batch in args.batch:
        b = synthetic_batch(fp32.cfg, batch)
        noise = torch.randn(batch, fp32.cfg.action_horizon, fp32.cfg.action_dim, generator=torch.Generator().manual_seed(2))
        ref, base = None, None
        for name in PRECISIONS:
            out = chunk(models[name], b, noise, name)  # warm-up (and int8's compile)
            t = time.process_time()
            for _ in range(args.repeats):
                chunk(models[name], b, noise, name)
            ms = 1000 * (time.process_time() - t) / args.repeats / batch
            ref = out if ref is None else ref
            base = ms if base is None else base
            dev = (out - ref).abs()
            print(f"{batch:>6}{name:>11}{ms:>15.2f}{base / ms:>8.2f}x{dev.max():>10.4f}{dev.mean():>11.5f}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
