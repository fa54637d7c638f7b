"""Backward-only credit-routing operators (Appendix C.3 and C.4).

`route(x, mode, perm)` returns `x` unchanged in the forward pass (bit-identical values, no copy) and
changes only the gradient that flows back into `x`:

- "native":  the gradient is unchanged;
- "block":   the gradient is zero (Appendix C.3 "credit blocked"; Appendix C.4 "Block");
- "shuffle": the gradient arriving at patch j is delivered to patch perm[b, j] (a random spatial
             permutation per sample, values preserved; Appendix C.3 "credit shuffled", C.1 "shuffled
             route", C.4 "Shuffle");
- "pool16" / "pool4" / "pool1": the patchwise gradient is averaged within a 4x4 / 2x2 / 1x1 grid of
             regions over the sqrt(N) x sqrt(N) patch grid, each regional mean is copied back to its
             patches, and the result is rescaled to the sample's original gradient norm (Appendix C.4).

Blocking returns explicit zeros rather than cutting the graph, so that upstream parameters receive a
zero gradient (an optimiser still applies weight decay to them) and `torch.autograd.grad` on a
blocked input returns zeros instead of failing as "unused".
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from predroute.names import ROUTES

# region-grid side for each pooled route: Pool-k has k regions
POOL_GRID = {"pool16": 4, "pool4": 2, "pool1": 1}


def draw_permutation(batch: int, n: int, generator: torch.Generator | None = None) -> Tensor:
    """One random permutation of the n patch positions per sample: (batch, n) int64.

    Rows are independent uniform permutations (argsort of uniform noise), drawn from `generator`.
    """
    noise = torch.rand(batch, n, generator=generator)
    return noise.argsort(dim=1)


def route(x: Tensor, mode: str, perm: Tensor | None = None) -> Tensor:
    """Identity forward; backward changed by `mode` (see module docstring).

    x: (B, N, D) patch activations (N a perfect square for the pooled routes).
    perm: (B, N) int64 permutations, required for "shuffle" (see `draw_permutation`).
    """
    if mode == "native":
        return x
    if mode == "block":
        return _Block.apply(x)
    if mode == "shuffle":
        if perm is None:
            raise ValueError("route(mode='shuffle') needs perm: a (B, N) permutation from draw_permutation")
        if perm.shape != x.shape[:2]:
            raise ValueError(f"route: perm has shape {tuple(perm.shape)}, expected {tuple(x.shape[:2])}")
        return _Shuffle.apply(x, perm.to(x.device))
    if mode in POOL_GRID:
        _check_grid(x.shape[1], POOL_GRID[mode])
        return _Pool.apply(x, POOL_GRID[mode])
    raise ValueError(f"route: unknown mode {mode!r}; expected one of {', '.join(ROUTES)}")


def _check_grid(n: int, grid: int) -> None:
    side = math.isqrt(n)
    if side * side != n or side % grid:
        raise ValueError(f"route: {n} patches do not form a square grid divisible into {grid}x{grid} regions")


def shuffle_gradient(g: Tensor, perm: Tensor) -> Tensor:
    """Deliver row j of g (B, N, D) to row perm[b, j]: out[b, perm[b, j]] = g[b, j]."""
    index = perm.unsqueeze(-1).expand_as(g)
    return torch.empty_like(g).scatter_(1, index, g)


def pool_gradient(g: Tensor, grid: int, eps: float = 1e-30) -> Tensor:
    """Regional mean of g (B, N, D) on a grid x grid region grid, copied back, per-sample norm kept (C.4)."""
    b, n, d = g.shape
    side = math.isqrt(n)
    s = side // grid
    regions = g.reshape(b, grid, s, grid, s, d).mean(dim=(2, 4), keepdim=True)
    pooled = regions.expand(b, grid, s, grid, s, d).reshape(b, n, d)
    norm_in = g.reshape(b, n * d).norm(dim=1)  # reshape, not flatten: vmap-safe
    norm_out = pooled.reshape(b, n * d).norm(dim=1)
    # a sample whose regional means all vanish keeps a zero gradient rather than dividing by zero
    scale = torch.where(norm_out > eps, norm_in / norm_out.clamp_min(eps), torch.zeros_like(norm_in))
    return pooled * scale.view(b, 1, 1)


class _Block(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g):
        return torch.zeros_like(g)


class _Shuffle(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, perm):
        ctx.save_for_backward(perm)
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g):
        (perm,) = ctx.saved_tensors
        return shuffle_gradient(g, perm), None


class _Pool(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, grid):
        ctx.grid = grid
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g):
        return pool_gradient(g, ctx.grid), None
