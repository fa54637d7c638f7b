"""Batched versus 16-pass same-region gradient share on the `paper` architecture (Appendix C.1).

    python benchmarks/credit.py [--interface vision] [--clips 8] [--micro 1 2 8] [--repeats 3] [--profile]

The `paper` model shape (12 blocks, width 192, 128x128 input, 8x8 patch grid) at initialization, on
tabletop clips. For each micro-batch size (clips per call), the 16 regional gradients of all clips are
computed two ways, and the same-region shares and the times are printed side by side:
  batched    one forward + one batched backward (`is_grads_batched`), what credit.py uses;
  16-pass    16 x (forward + backward), the naive loop (`regional_gradients_loop`);
  1F+16B     one forward and 16 single backwards on its retained graph, the plain way to share the
             forward (timed only: it is what the batched backward has to beat to be worth batching).
Also printed, to explain the ratio: the forward alone (F: credit_terms, teacher included) and one
backward (Bk: one region's gradient), and the speed-up that sharing the forward can give at most when
the batched backward costs exactly 16 single backwards: 16 (F + Bk) / (F + 16 Bk).
A second line per micro-batch size splits the speed-up into work and rate. Work: the matrix-product
FLOPs of each path as `torch.utils.flop_counter` counts them on one forward (F) and one single backward
(Bk) - batched F + 16 Bk, 16-pass 16 (F + Bk); the CPU flash-attention kernels are not counted, in
either path. Rate: each path's FLOPs over its time. speed-up = work ratio x rate ratio, so a target
speed-up above the work ratio needs the batched path to run faster per FLOP than the loop; the line
prints by how much.
Runs with ONE torch thread (printed). `--profile` prints the top operators of one batched call.
"""

from __future__ import annotations

import argparse
import os
import time
from functools import partial

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402
from train_step import matmul_peak  # noqa: E402  (benchmarks/, next to this script)

from predroute.diagnostics import credit  # noqa: E402
from predroute.diagnostics.credit_cli import clip_batch, init_config  # noqa: E402


def timed(fn, repeats: int):
    """Best wall time of `repeats` calls (the machine is shared: the minimum is the least disturbed)."""
    best, result = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def over_clips(fn, terms, obs_t, obs_th, micro: int):
    """Regional gradients of all clips, `micro` clips per call: (R, n, N, D)."""
    parts = [fn(terms, obs_t[s:s + micro], obs_th[s:s + micro]).detach() for s in range(0, len(obs_t), micro)]
    return torch.cat(parts, dim=1)


def shared_forward(terms, obs_t, obs_th, grid: int = 4):
    """The regional gradients from one forward and R single backwards on its retained graph."""
    acts, loss = terms(obs_t, obs_th)
    masks = credit.region_masks(loss.shape[1], grid).to(loss)
    return torch.stack([torch.autograd.grad((loss * m).sum(), acts, retain_graph=r + 1 < len(masks))[0]
                        for r, m in enumerate(masks)])


def one_pass(terms, obs_t, obs_th, micro: int) -> tuple[float, float]:
    """(forward seconds, single-backward seconds) summed over the micro-batches."""
    fwd = bwd = 0.0
    for s in range(0, len(obs_t), micro):
        t0 = time.perf_counter()
        acts, loss = terms(obs_t[s:s + micro], obs_th[s:s + micro])
        t1 = time.perf_counter()
        torch.autograd.grad(loss[:, :4].sum(), acts)  # any one region's cotangent costs the same
        fwd, bwd = fwd + t1 - t0, bwd + time.perf_counter() - t1
    return fwd, bwd


def work(terms, obs_t, obs_th) -> tuple[float, float]:
    """(forward FLOPs, single-backward FLOPs) of all the clips, as `FlopCounterMode` counts them; both
    are linear in the clips, so every micro-batch size sums to these same totals."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as count:
        acts, loss = terms(obs_t, obs_th)
    fwd = count.get_total_flops()
    with FlopCounterMode(display=False) as count:
        torch.autograd.grad(loss[:, :4].sum(), acts)
    return float(fwd), float(count.get_total_flops())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--interface", default="vision", choices=["vision", "special", "shuffled"])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--clips", type=int, default=8)
    ap.add_argument("--micro", type=int, nargs="+", default=[1, 2, 8])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--target", type=float, default=5.0, help="speed-up target the work line refers to")
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)

    from predroute.models.forecast import build_model

    cfg = init_config(args.preset, args.interface)
    model = build_model(cfg.model, seed=0).eval()
    obs_t, obs_th = clip_batch("object", cfg.model.image_size, cfg.horizon, args.clips, 2, 12345)
    terms = model.credit_terms
    peak = matmul_peak()
    wf, wb = work(terms, obs_t, obs_th)
    w_b, w_l = wf + 16 * wb, 16 * (wf + wb)  # batched, 16-pass
    m = cfg.model
    side = m.image_size // m.patch_size
    print(f"preset {args.preset}: depth {m.depth}, width {m.width}, {m.image_size}x{m.image_size} input, "
          f"{side}x{side} grid, interface {args.interface}; {args.clips} tabletop clips; "
          f"torch threads {torch.get_num_threads()}; best of {args.repeats}; load average "
          f"{os.getloadavg()[0]:.1f} (shared machine)")
    header = (f"{'micro':>5s} {'batched s':>10s} {'16-pass s':>10s} {'speed-up':>9s} {'share batched':>14s} "
              f"{'share 16-pass':>14s} {'F s':>7s} {'Bk s':>7s} {'bound':>6s} {'1F+16B s':>9s}")
    print(header)
    for micro in args.micro:
        batched = partial(over_clips, credit.regional_gradients, terms, obs_t, obs_th, micro)
        looped = partial(over_clips, credit.regional_gradients_loop, terms, obs_t, obs_th, micro)
        t_b, g_b = timed(batched, args.repeats)
        t_l, g_l = timed(looped, args.repeats)
        t_s, _ = timed(partial(over_clips, shared_forward, terms, obs_t, obs_th, micro), args.repeats)
        f, b = min((one_pass(terms, obs_t, obs_th, micro) for _ in range(args.repeats)), key=sum)
        s_b, s_l = (credit.same_region_share_from_routing(credit.routing_matrix(g), 4).mean().item()
                    for g in (g_b, g_l))
        bound = 16 * (f + b) / (f + 16 * b)
        print(f"{micro:5d} {t_b:10.3f} {t_l:10.3f} {t_l / t_b:8.2f}x {s_b:14.6f} {s_l:14.6f} "
              f"{f:7.3f} {b:7.3f} {bound:5.2f}x {t_s:9.3f}")
        rel = ((g_b - g_l).norm() / g_l.norm()).item()
        print(f"      relative difference of the regional gradients, batched vs 16-pass: {rel:.1e}")
        r_b, r_l = w_b / t_b / 1e9, w_l / t_l / 1e9
        print(f"      work: batched {w_b / 1e9:.1f} GFLOP, 16-pass {w_l / 1e9:.1f} GFLOP, ratio {w_l / w_b:.2f}x; "
              f"rate: batched {r_b:.1f} GFLOP/s, 16-pass {r_l:.1f} GFLOP/s; {args.target:g}x needs the batched "
              f"path at {args.target * w_b / w_l:.2f}x the loop's rate ({args.target * w_b / w_l * r_l:.0f} "
              f"GFLOP/s; this thread's matmul peak {peak:.0f})")
    if args.profile:
        profile(terms, obs_t[: args.micro[-1]], obs_th[: args.micro[-1]])


def profile(terms, obs_t, obs_th) -> None:
    """Top operators by self CPU time of one batched call (forward + batched backward)."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    credit.regional_gradients(terms, obs_t, obs_th)
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        credit.regional_gradients(terms, obs_t, obs_th)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


if __name__ == "__main__":
    main()
