"""Training-step throughput at the `cpu` preset, predroute's model vs a straightforward reference.

For both interfaces (vision, special) this times one full training step (L_fut forward + backward,
AdamW step, LR-scheduler step, EMA update) of
- predroute: `build_model` + `predroute.train.loop.train_step`, the loop's own step;
- reference: the same shapes built from nn.TransformerEncoder (pre-norm, GELU), a Conv2d patch
  embedding, a `copy.deepcopy` EMA target run once per frame, and a plain python EMA loop
  (`p_k.data.mul_(m).add_((1 - m) * p_q.data)`),
and reports achieved GFLOP/s as a fraction of this machine's fp32 matmul peak (one large torch.mm).
The machine is shared, so every round times a 2048^3 torch.mm (best of 2) next to one step of each contender
and the fraction is the median over rounds of (step FLOP/s) / (that round's matmul FLOP/s).

FLOPs are counted analytically (multiply-add = 2 FLOPs), per image with L tokens of width D, N patches
of p x p x 3 pixels, depth d, MLP ratio 4, target width Dt:
    F_enc(L) = d (24 L D^2 + 4 L^2 D) + 2 N (3 p^2) D        (qkv 6LD^2, proj 2LD^2, MLP 16LD^2,
                                                              QK^T and AV 2L^2D each, patch embed)
    F_head   = 2 N D Dt,   F_patch = 2 N (3 p^2) D
    step     = B [3 (F_enc(L_online) + F_head) - F_patch + 2 F_enc(N)]
online forward + backward ~ 3x forward, except the patch embedding, whose backward needs the weight
gradient only (no gradient to the pixels): 2x; the EMA target encodes the two frames (t, t+h), 1x
each, on the N patch tokens only. L_online = N (vision) or 2N (special: M = N appended tokens). LayerNorm,
softmax, GELU and the optimizer are not counted, so the fraction is a lower bound on useful work.

Run: OMP_NUM_THREADS=1 python benchmarks/train_step.py [--steps 8] [--profile] [--chunks 2048,4096,0]
`--chunks` also times predroute's step at each listed `ForecastModel.cpu_chunk_tokens` (0: no split),
in the same rounds, which is how the default was chosen.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402
from torch import nn  # noqa: E402

from predroute.models.forecast import build_model  # noqa: E402
from predroute.train.loop import train_step  # noqa: E402
from predroute.train.presets import get_preset  # noqa: E402
from predroute.train.schedule import build_optimizer, build_scheduler  # noqa: E402

THREADS = 1


def matmul_peak(n: int = 2048, repeats: int = 5) -> float:
    """Best fp32 GFLOP/s of an n x n x n torch.mm on this thread."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def gemm_ceiling(m, batch: int, rounds: int = 5) -> float:
    """Fraction of the matmul peak that the step's Linear GEMMs alone reach: the median over rounds
    of (their FLOP/s) / (a 2048^3 torch.mm's FLOP/s in the same round).

    The GEMMs: per block, qkv (D -> 3D), proj (D -> D), fc1 (D -> 4D), fc2 (4D -> D) forward on the
    online rows (B L_online) and on the target rows (2 B N), plus the online backward, dX = dY W^T
    and dW = X^T dY. Every one has an inner or outer size of D (96 at the cpu preset), far from the
    2048^3 of the peak: this is what the bulk of the step can reach at best, before any other op.
    """
    d, n = m.width, m.num_patches
    online = batch * (n if m.interface == "vision" else 2 * n)
    shapes = []  # (rows, inner, cols) of each product
    for k, out in ((d, 3 * d), (d, d), (d, 4 * d), (4 * d, d)):
        shapes += [(online, k, out), (online, out, k), (k, online, out), (2 * batch * n, k, out)]
    operands = [(torch.randn(r, i), torch.randn(i, c)) for r, i, c in shapes]
    flops = sum(2 * r * i * c for r, i, c in shapes)
    ratios = []
    for _ in range(rounds + 1):
        peak = matmul_peak(repeats=2)
        t = time.perf_counter()
        for a, b in operands:
            torch.mm(a, b)
        ratios.append(flops / (time.perf_counter() - t) / 1e9 / peak)
    return statistics.median(ratios[1:])  # the first round warms the allocator up


def step_flops(m, batch: int) -> float:
    """Analytic FLOPs of one training step (module docstring)."""
    n, d, p = m.num_patches, m.width, m.patch_size
    enc = lambda L: m.depth * (24 * L * d * d + 4 * L * L * d) + 2 * n * 3 * p * p * d
    online = n if m.interface == "vision" else 2 * n
    patch = 2 * n * 3 * p * p * d  # its backward is dW only: counted 2x, not 3x
    return batch * (3 * (enc(online) + 2 * n * d * d) - patch + 2 * enc(n))


class ReferenceEncoder(nn.Module):
    """Conv2d patches + learned positions + nn.TransformerEncoder (pre-norm) + final LayerNorm."""

    def __init__(self, m):
        super().__init__()
        self.patch = nn.Conv2d(3, m.width, m.patch_size, stride=m.patch_size)
        self.pos = nn.Parameter(torch.randn(1, m.num_patches, m.width) * 0.02)
        layer = nn.TransformerEncoderLayer(m.width, m.heads, 4 * m.width, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, m.depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(m.width)

    def embed(self, x):  # (B, 3, S, S) -> (B, N, D)
        return self.patch(x * 2 - 1).flatten(2).transpose(1, 2) + self.pos

    def forward(self, x, extra=None):  # extra (B, M, D) special tokens appended to the sequence
        h = self.embed(x)
        h = h if extra is None else torch.cat((h, extra), 1)
        return self.norm(self.blocks(h))


class ReferenceModel(nn.Module):
    """The straightforward baseline: deep-copied EMA target, one target forward per frame."""

    def __init__(self, m):
        super().__init__()
        self.m, n = m, m.num_patches
        self.encoder = ReferenceEncoder(m)
        self.target = copy.deepcopy(self.encoder).requires_grad_(False)
        self.special = nn.Parameter(torch.randn(1, n, m.width) * 0.02) if m.interface != "vision" else None
        self.query = nn.Parameter(torch.zeros(1, n, m.width)) if m.interface != "vision" else None
        self.head = nn.Sequential(nn.LayerNorm(m.width), nn.Linear(m.width, m.width))

    def forward(self, obs_t, obs_th):
        x_t = obs_t.permute(0, 3, 1, 2).float() / 255
        x_th = obs_th.permute(0, 3, 1, 2).float() / 255
        with torch.no_grad():
            r = self.target(x_th) - self.target(x_t)
        n = self.m.num_patches
        if self.special is None:
            z = self.encoder(x_t)
        else:
            z = self.encoder(x_t, self.special.expand(len(x_t), -1, -1))[:, n:] + self.query
        norms = r.norm(dim=-1)
        w = norms / (norms.mean(1, keepdim=True) + 1e-6)
        per = w * (self.head(z) - r).pow(2).mean(-1)
        return per.mean(), {"per_target": per.detach()}

    @torch.no_grad()
    def update_target(self):
        mom = self.m.ema_momentum
        for pk, pq in zip(self.target.parameters(), self.encoder.parameters(), strict=True):
            pk.data.mul_(mom).add_((1.0 - mom) * pq.data)


def make(kind: str, m, cfg):
    torch.manual_seed(0)
    model = build_model(m, seed=0) if kind == "predroute" else ReferenceModel(m)
    opt = build_optimizer(model, cfg) if kind == "predroute" else torch.optim.AdamW(model.parameters(), lr=cfg.lr,
                                                                                   weight_decay=cfg.weight_decay)
    return model.train(), opt, build_scheduler(opt, cfg)


def batch(cfg, seed: int):
    g = torch.Generator().manual_seed(seed)
    shape = (cfg.batch_size, cfg.data_size, cfg.data_size, 3)
    return tuple(torch.randint(0, 256, shape, dtype=torch.uint8, generator=g) for _ in range(2))


def time_steps(contenders: dict, cfg, steps: int, warmup: int = 2) -> tuple[dict, list[float]]:
    """Seconds per step of each contender and the matmul peak, measured round by round.

    Each round times a 2048^3 torch.mm (best of 2) and then one step of every contender, so a change of load
    on this shared machine hits the peak and all contenders alike; fractions are taken per round.
    """
    times, peaks = {k: [] for k in contenders}, []
    frames = batch(cfg, 0)
    for i in range(warmup + steps):
        peak = matmul_peak(repeats=2)  # best of 2: one disturbed mm would understate the peak
        for name, (model, opt, sched) in contenders.items():
            t = time.perf_counter()
            train_step(model, model, opt, sched, dict(zip(("obs_t", "obs_th"), frames, strict=True)))
            if i >= warmup:
                times[name].append(time.perf_counter() - t)
        if i >= warmup:
            peaks.append(peak)
    return times, peaks


CATEGORIES = {  # aten op name prefix -> what it is, for the summary line of the profile
    "matmul": ("aten::addmm", "aten::mm", "aten::bmm", "aten::matmul"),
    "attention": ("aten::_scaled_dot_product", "aten::_softmax"),
    "gelu": ("aten::gelu",),
    "layer_norm": ("aten::native_layer_norm",),
    "optimizer+EMA": ("aten::_foreach", "aten::_fused_adamw", "aten::lerp", "aten::addcdiv", "aten::addcmul"),
    "copies": ("aten::copy_", "aten::clone", "aten::cat", "aten::contiguous"),
}


def profile(model, opt, sched, cfg, rows: int = 15) -> None:
    """Top ops by self CPU time over 2 steps, and their share by category."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    frames = batch(cfg, 1)
    train_step(model, model, opt, sched, dict(zip(("obs_t", "obs_th"), frames, strict=True)))
    with torch_profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for _ in range(2):
            train_step(model, model, opt, sched, dict(zip(("obs_t", "obs_th"), frames, strict=True)))
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    shares = {k: sum(e.self_cpu_time_total for e in events if e.key.startswith(v)) / total
              for k, v in CATEGORIES.items()}
    shares["other"] = 1.0 - sum(shares.values())
    print("   self-CPU share: " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in shares.items()))
    print(prof.key_averages(group_by_input_shape=True).table(sort_by="self_cpu_time_total", row_limit=rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=8, help="timed steps per contender")
    parser.add_argument("--profile", action="store_true", help="always print the profiler table")
    parser.add_argument("--chunks", type=lambda v: [int(c) for c in v.split(",")], default=[],
                        help="comma-separated cpu_chunk_tokens values to time predroute at, besides its default")
    args = parser.parse_args()
    torch.set_num_threads(THREADS)
    cfg = get_preset("cpu")
    peak = matmul_peak()
    print(f"threads: {torch.get_num_threads()}   fp32 matmul peak (2048^3 torch.mm, best of 5): {peak:.1f} GFLOP/s")
    print(f"preset cpu: batch {cfg.batch_size}, {cfg.model.image_size}x{cfg.model.image_size}, "
          f"patch {cfg.model.patch_size}, depth {cfg.model.depth}, width {cfg.model.width}, heads {cfg.model.heads}")
    print(f"{'interface':<10}{'model':<11}{'s/step':>9}{'GFLOP/step':>12}{'GFLOP/s':>10}{'% peak':>8}{'vs ref':>8}")
    for interface in ("vision", "special"):
        m = dataclasses.replace(cfg.model, interface=interface)
        contenders = {k: make(k, m, cfg) for k in ("predroute", "reference")}
        for tokens in args.chunks:
            contenders[f"chunk={tokens}"] = make("predroute", m, cfg)
            contenders[f"chunk={tokens}"][0].cpu_chunk_tokens = tokens
        times, peaks = time_steps(contenders, cfg, args.steps)
        flops = step_flops(m, cfg.batch_size) / 1e9
        med = {k: statistics.median(v) for k, v in times.items()}
        frac = {k: statistics.median(flops / t / p for t, p in zip(v, peaks, strict=True)) for k, v in times.items()}
        for name in contenders:
            print(f"{interface:<10}{name:<11}{med[name]:>9.3f}{flops:>12.2f}{flops / med[name]:>10.1f}"
                  f"{100 * frac[name]:>7.1f}%{med['reference'] / med[name]:>7.2f}x")
        print(f"{'':<10}(matmul peak in these rounds: median {statistics.median(peaks):.1f} GFLOP/s; the step's "
              f"Linear GEMM shapes alone reach {100 * gemm_ceiling(m, cfg.batch_size):.0f}% of it)")
        if args.profile or frac["predroute"] < 0.5 or med["predroute"] > med["reference"]:
            print(f"-- {interface}: predroute misses a target (>= 50% of peak, faster than reference); "
                  "top ops by self CPU time over 2 steps:")
            profile(*contenders["predroute"], cfg)

if __name__ == "__main__":
    main()
