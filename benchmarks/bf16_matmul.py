"""Benchmark: one-thread matrix-product throughput in fp32 and in bf16 on this CPU, side by side, with the
CPU's bf16 capabilities, so a user can tell whether `--precision bf16` (bfloat16 autocast of a policy's
inference) can pay off here before running an evaluation with it.

    python benchmarks/bf16_matmul.py [--sizes 128 512] [--repeats 20]

Prints GFLOP/s per size and dtype (CPU time of this process, `time.process_time`) and the bf16/fp32
ratio. Without AVX512-BF16 or AMX-BF16, torch emulates bf16 products and the ratio is far below 1.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

torch.set_num_threads(1)


def gflops(n: int, dtype: torch.dtype, repeats: int, seed: int = 0) -> float:
    g = torch.Generator().manual_seed(seed)
    a, b = (torch.randn(n, n, generator=g).to(dtype) for _ in range(2))
    for _ in range(3):  # warm-up
        a @ b
    t = time.process_time()
    for _ in range(repeats):
        a @ b
    return 2 * n ** 3 * repeats / max(time.process_time() - t, 1e-9) / 1e9


def main(argv=None) -> None:
    from predroute.policies.config import bf16_unsupported

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 512])
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args(argv)
    caps = torch.cpu.get_capabilities()
    print(f"CPU: {caps.get('cpu_name')}, torch capability {torch.backends.cpu.get_cpu_capability()}, "
          f"avx512_bf16={caps.get('avx512_bf16')}, amx_bf16={caps.get('amx_bf16')}, threads={torch.get_num_threads()}")
    print("| n | fp32 GFLOP/s | bf16 GFLOP/s | bf16 / fp32 |\n|---:|---:|---:|---:|")
    for n in args.sizes:
        f32, b16 = gflops(n, torch.float32, args.repeats), gflops(n, torch.bfloat16, args.repeats)
        print(f"| {n} | {f32:.2f} | {b16:.2f} | {b16 / f32:.3f} |", flush=True)
    print(f"\n--precision bf16 here: {bf16_unsupported('cpu') or 'bf16 matrix instructions present'}")


if __name__ == "__main__":
    main()
