"""Where a policy chunk's attention time goes, and whether another CPU kernel would do it faster (issue 14).

    OMP_NUM_THREADS=1 python benchmarks/attention_kernels.py [--run RUN] [--batch 100] [--precision int8]

Runs one action chunk at batch B (the evaluator's batch) and records every attention call's shapes and
CPU time (`F.scaled_dot_product_attention`, which the vision tower, the prefix and the action expert all
call), then prints each shape's share of the chunk. For each shape it times the alternatives on random
inputs of that shape and the policy's key mask: the fused kernel the policy uses (SDPA's flash kernel on
the CPU), SDPA's math backend, an explicit baddbmm + softmax + bmm, the same compiled with
`torch.compile`, and the flash kernel in bf16. Times are CPU ms of this process (`time.process_time`),
one thread, after two warm-up calls; max |difference| from the fused fp32 result is printed beside each.
Without --run: the `cpu` preset's vision-interface policy, its weights moved by noise
(`policy_precision.py`'s stand-in).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import collections  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from policy import synthetic_batch  # noqa: E402  (benchmarks/, next to this script)
from policy_precision import chunk, policy  # noqa: E402

from predroute.policies.quantize import quantized  # noqa: E402


def cpu_ms(f, repeats: int) -> float:
    f()
    f()
    t = time.process_time()
    for _ in range(repeats):
        f()
    return (time.process_time() - t) / repeats * 1e3


def recorded_calls(model, b: dict, noise) -> tuple[dict, float]:
    """({(q shape, k shape, masked): [calls, CPU s, a mask]}, the chunk's CPU s) of one chunk, after a
    warm-up chunk. An int8 model comes quantized, so the chunk itself runs without autocast."""
    fused, calls = F.scaled_dot_product_attention, collections.defaultdict(lambda: [0, 0.0, None])

    def timed(q, k, v, attn_mask=None, **kw):
        t = time.process_time()
        out = fused(q, k, v, attn_mask=attn_mask, **kw)
        row = calls[(tuple(q.shape), tuple(k.shape), attn_mask is not None)]
        row[0], row[1], row[2] = row[0] + 1, row[1] + time.process_time() - t, attn_mask
        return out

    with torch.no_grad():
        chunk(model, b, noise, "fp32")
        F.scaled_dot_product_attention = timed
        try:
            t = time.process_time()
            chunk(model, b, noise, "fp32")
            total = time.process_time() - t
        finally:
            F.scaled_dot_product_attention = fused
    return dict(calls), total


def alternatives(q_shape, k_shape, mask, repeats: int) -> dict[str, tuple[float, float]]:
    """{kernel: (CPU ms per call, max |diff| from the fused fp32 result)} on random inputs of these shapes."""
    g = torch.Generator().manual_seed(0)
    q = torch.randn(q_shape, generator=g)
    k, v = torch.randn(k_shape, generator=g), torch.randn(k_shape, generator=g)
    b, h, lq, d = q_shape
    lk = k_shape[2]
    m = None if mask is None else mask.float()
    zeros = torch.zeros(b, 1, 1, lk)

    def explicit(q, k, v, m):
        m = zeros if m is None else m
        s = torch.baddbmm(m.expand(b, h, lq, lk).reshape(b * h, lq, lk), q.reshape(b * h, lq, d),
                          k.reshape(b * h, lk, d).transpose(1, 2), alpha=d ** -0.5)
        return torch.bmm(s.softmax(-1), v.reshape(b * h, lk, d)).view(b, h, lq, d)

    compiled = torch.compile(explicit, dynamic=False)
    qb, kb, vb = q.bfloat16(), k.bfloat16(), v.bfloat16()
    mb = None if m is None else m.bfloat16()

    def math():
        with torch.nn.attention.sdpa_kernel(torch.nn.attention.SDPBackend.MATH):
            return F.scaled_dot_product_attention(q, k, v, attn_mask=m)

    runs = {"fused (policy)": lambda: F.scaled_dot_product_attention(q, k, v, attn_mask=m),
            "sdpa math": math,
            "baddbmm+softmax+bmm": lambda: explicit(q, k, v, m),
            "compiled explicit": lambda: compiled(q, k, v, m),
            "fused bf16": lambda: F.scaled_dot_product_attention(qb, kb, vb, attn_mask=mb)}
    with torch.no_grad():
        ref = runs["fused (policy)"]()
        return {name: (cpu_ms(f, repeats), float((f().float() - ref).abs().max())) for name, f in runs.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default=None, help="a trained policy run (default: the cpu preset, noised)")
    p.add_argument("--batch", type=int, default=100)
    p.add_argument("--precision", choices=("fp32", "int8"), default="fp32",
                   help="int8: the linear layers quantized (policies.quantize); attention stays fp32")
    p.add_argument("--repeats", type=int, default=10)
    args = p.parse_args()
    torch.set_num_threads(1)
    model = policy(args.run)
    if args.precision == "int8":
        model = quantized(model)
    cfg = model.cfg
    b = synthetic_batch(cfg, args.batch)
    noise = torch.randn(args.batch, cfg.action_horizon, cfg.action_dim, generator=torch.Generator().manual_seed(1))
    a = torch.randn(1024, 1024)
    peak = 2 * 1024 ** 3 / cpu_ms(lambda: a @ a, 5) * 1e-6
    calls, total = recorded_calls(model, b, noise)
    attention = sum(c[1] for c in calls.values())
    print(f"one chunk at batch {args.batch}, {args.precision}: {total * 1e3:.0f} CPU ms, of it attention "
          f"{attention * 1e3:.0f} ms ({100 * attention / total:.0f}%), {torch.get_num_threads()} thread; "
          f"this thread's fp32 GEMM (1024^3): {peak:.0f} GFLOP/s")
    for (qs, ks, masked), (n, seconds, mask) in sorted(calls.items(), key=lambda kv: -kv[1][1]):
        gflops = 4 * qs[0] * qs[1] * qs[2] * ks[2] * qs[3] * 1e-9
        print(f"\nq {qs} k {ks}{' masked' if masked else ''}: {n} calls, {seconds * 1e3:.0f} ms in the chunk "
              f"({100 * seconds / total:.0f}%), {gflops * n / seconds:.1f} GFLOP/s")
        for name, (ms, diff) in alternatives(qs, ks, mask, args.repeats).items():
            print(f"  {name:<22} {ms:7.2f} ms/call  {gflops / ms * 1e3:6.1f} GFLOP/s  max|diff| {diff:.1e}")


if __name__ == "__main__":
    main()
