"""Where forecast credit lands on the visual stream (Appendix C.1, C.2 credit maps, Figure C.1).

Model-agnostic through one protocol, `Terms`: a callable `terms(obs_t, obs_th) -> (acts, per_target_loss)`
where `acts` (B, N, D) are the visual-token activations to differentiate at, still in the graph (the
controlled ViT: the input of the first block; a VLA: the prefix image embeddings), and `per_target_loss`
(B, Nt) are the per-target forecast losses l_i, target i sitting at cell i of a sqrt(Nt) x sqrt(Nt) grid
in row-major order (Nt = N for the controlled model; Nt = 16 for a region-pooled VLA forecast).
`ForecastModel.credit_terms` implements it.

Definitions (Appendix C.1):
- routing matrix p_ij = ||dl_i/dv_j||_2 / sum_j' ||dl_i/dv_j'||_2 for forecast region i (the sum of the
  per-target losses of the targets inside region i of a `grid` x `grid` region grid) and visual patch j,
  computed per sample. The share uses the plain (not squared) per-patch gradient norm, so that it is the
  row sum of this same p_ij inside the corresponding region - the quantity the paper's routing figure
  prints as "the share of credit that reaches it";
- same-region gradient share: sum of p_ij over the patches j of region i, averaged over the regions and
  the samples; 1/grid^2 (1/16) when the gradient destination does not depend on the source region;
- region-to-region routing: A[i, s] = sum of p_ij over the patches j of input region s (rows sum to 1);
- centered gradient rank: G (N, D) the gradient of the full forecast loss at the visual activations,
  G_c = (I - 11^T/N) G, rank_eff(G_c) = exp(-sum_k p_k log p_k), p_k = s_k^2 / sum_l s_l^2, averaged
  over samples;
- shuffled-route reference: the same gradients with the patch axis permuted by one random permutation
  per sample (values preserved, destination randomised).

All `grid`^2 regional gradients come from one forward and one batched backward
(`torch.autograd.grad(..., is_grads_batched=True)`); `regional_gradients_loop` is the 16-pass reference
(one full forward and backward per region) used by tests and `benchmarks/credit.py`. A sample whose
regional gradient is exactly zero (a blocked route; a static clip, whose motion weights are all zero)
has no defined share or rank: it is NaN and left out of the averages (`nanmean`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from predroute.routing import draw_permutation
from predroute.targets import region_index as targets_region_index

Terms = Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]  # (obs_t, obs_th) -> (acts (B,N,D), loss (B,Nt))


def region_index(n: int, grid: int) -> Tensor:
    """Region id (row-major on the grid x grid region grid) of each cell of a sqrt(n) x sqrt(n) grid: (n,)."""
    side = math.isqrt(n)
    if side * side != n or side % grid:
        raise ValueError(f"{n} cells do not form a square grid divisible into {grid}x{grid} regions")
    return targets_region_index(side, grid * grid)


def region_masks(n: int, grid: int) -> Tensor:
    """(grid^2, n) float 0/1: mask[r, i] = 1 when cell i lies in region r."""
    idx = region_index(n, grid)
    return (idx.unsqueeze(0) == torch.arange(grid * grid).unsqueeze(1)).float()


def regional_gradients(terms: Terms, obs_t, obs_th, grid: int = 4, chunk: int | None = None) -> Tensor:
    """d(sum of the losses of region r)/d acts for every region r: (R, B, N, D), R = grid^2.

    One forward; the R cotangents go through one batched backward (`chunk` regions at a time when
    memory is short, still from the same forward).

    `is_grads_batched` runs the backward under PyTorch's legacy vmap, which has no batching rule for
    the LayerNorm, GELU and CPU flash-attention backwards: those loop over the R cotangents. Measured
    on the paper architecture (one thread), neither alternative was faster overall: `torch.func.vmap`
    over `torch.func.vjp` (batches LayerNorm and GELU, not CPU flash attention), and batch-friendly
    backward formulas for the three ops (faster at 1 clip per call, slower at 2 and 8). At 8 clips per
    call, R single backwards on the retained graph beat this batched one (`benchmarks/credit.py`,
    column 1F+16B); at 1 and 2 clips the batched backward is faster.
    """
    acts, loss = terms(obs_t, obs_th)
    masks = region_masks(loss.shape[1], grid).to(loss)  # (R, Nt)
    cot = masks.unsqueeze(1).expand(-1, loss.shape[0], -1)  # (R, B, Nt)
    chunk = chunk or cot.shape[0]
    parts = []
    for start in range(0, cot.shape[0], chunk):
        last = start + chunk >= cot.shape[0]
        (g,) = torch.autograd.grad(
            loss, acts, cot[start : start + chunk], retain_graph=not last, is_grads_batched=True
        )
        parts.append(g)
    return torch.cat(parts)


def regional_gradients_loop(terms: Terms, obs_t, obs_th, grid: int = 4) -> Tensor:
    """Reference for `regional_gradients`: one full forward and backward per region (R passes)."""
    out = []
    for r in range(grid * grid):
        acts, loss = terms(obs_t, obs_th)
        mask = region_masks(loss.shape[1], grid)[r].to(loss)
        (g,) = torch.autograd.grad((loss * mask).sum(), acts)
        out.append(g)
    return torch.stack(out)


def routing_matrix(grads: Tensor) -> Tensor:
    """Per-sample row-normalised routing p (R, B, N) from regional gradients (R, B, N, D) (C.1)."""
    norms = grads.double().norm(dim=-1)  # (R, B, N) per-patch gradient norm
    total = norms.sum(dim=-1, keepdim=True)
    return norms / total  # NaN where a region sends no gradient at all


def region_matrix(p: Tensor, grid: int) -> Tensor:
    """Region-to-region routing A (..., R, R) from p (R, ..., N): A[i, s] = sum_{j in s} p_ij."""
    masks = region_masks(p.shape[-1], grid).to(p)  # (R, N)
    a = p @ masks.T  # (R, ..., R_in)
    return a.movedim(0, -2)


def same_region_share_from_routing(p: Tensor, grid: int) -> Tensor:
    """Same-region share per sample (B,) from p (R, B, N): mean over regions of A[i, i].

    Regions that send no gradient (NaN rows of p) are left out of the mean; a sample with none left
    (a static clip whose motion weights are all zero, a blocked route) is NaN.
    """
    a = region_matrix(p, grid)  # (B, R, R)
    return a.diagonal(dim1=-2, dim2=-1).nanmean(dim=-1)


def shuffle_patches(grads: Tensor, generator: torch.Generator) -> Tensor:
    """Shuffled-route reference: one random permutation of the patch axis per sample, (R, B, N, D)."""
    _, b, n, _ = grads.shape
    perm = draw_permutation(b, n, generator).to(grads.device)  # same permutation for every region
    index = perm.view(1, b, n, 1).expand_as(grads)
    return torch.empty_like(grads).scatter_(2, index, grads)


def centered_grad_rank_from_gradient(g: Tensor) -> Tensor:
    """rank_eff((I - 11^T/N) G) per sample (B,) for G (B, N, D) (Appendix C.1); NaN where G_c = 0."""
    gc = g.double() - g.double().mean(dim=1, keepdim=True)
    s2 = torch.linalg.svdvals(gc).pow(2)  # (B, min(N, D))
    p = s2 / s2.sum(dim=-1, keepdim=True)
    plogp = torch.where(p > 0, p * p.log(), torch.zeros_like(p))
    return torch.exp(-plogp.sum(dim=-1))


@dataclass(frozen=True)
class CreditAudit:
    """Credit diagnostics of one batch of clips (Appendix C.1); per-sample values, average with `.mean()`."""

    same_region_share: Tensor  # (B,) per-sample same-region gradient share
    shuffled_share: Tensor  # (B,) the same gradients after the shuffled-route reference permutation
    centered_grad_rank: Tensor  # (B,) per-sample centered gradient rank
    routing: Tensor  # (R, N) row-normalised routing p_ij averaged over samples
    regions: Tensor  # (R, R) region-to-region routing averaged over samples
    grid: int  # side of the region grid


def audit_batch(terms: Terms, obs_t, obs_th, grid: int = 4, generator: torch.Generator | None = None,
                chunk: int | None = None) -> CreditAudit:
    """All credit diagnostics of one batch from ONE forward and one batched backward."""
    grads = regional_gradients(terms, obs_t, obs_th, grid, chunk).detach()  # (R, B, N, D)
    p = routing_matrix(grads)
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    # the regions partition the targets, so their gradients sum to that of the full forecast loss
    # (up to the 1/Nt of the mean, to which the effective rank is invariant)
    full = grads.sum(dim=0)
    return CreditAudit(
        same_region_share=same_region_share_from_routing(p, grid),
        shuffled_share=same_region_share_from_routing(routing_matrix(shuffle_patches(grads, gen)), grid),
        centered_grad_rank=centered_grad_rank_from_gradient(full),
        routing=p.nanmean(dim=1),
        regions=region_matrix(p, grid).nanmean(dim=0),
        grid=grid,
    )


def same_region_share(terms: Terms, obs_t, obs_th, grid: int = 4) -> float:
    """Same-region gradient share of a batch (Appendix C.1), from one batched backward; chance 1/grid^2."""
    grads = regional_gradients(terms, obs_t, obs_th, grid).detach()
    return same_region_share_from_routing(routing_matrix(grads), grid).nanmean().item()


def same_region_share_loop(terms: Terms, obs_t, obs_th, grid: int = 4) -> float:
    """Reference for `same_region_share` with one forward and backward per region."""
    grads = regional_gradients_loop(terms, obs_t, obs_th, grid).detach()
    return same_region_share_from_routing(routing_matrix(grads), grid).nanmean().item()


def centered_grad_rank(terms: Terms, obs_t, obs_th) -> float:
    """Centered gradient rank of a batch (Appendix C.1), averaged over samples."""
    acts, loss = terms(obs_t, obs_th)
    (g,) = torch.autograd.grad(loss.mean(dim=1).sum(), acts)  # per-sample L_fut = mean_i l_i
    return centered_grad_rank_from_gradient(g.detach()).nanmean().item()


def credit_map(routing: Tensor, source: int) -> Tensor:
    """Credit map (side, side) of forecast region `source` from averaged routing p (R, N) (Appendix C.2)."""
    n = routing.shape[-1]
    side = math.isqrt(n)
    return routing[source].reshape(side, side)


def _save_figure(fig, path) -> None:
    from predroute.io import save_figure

    save_figure(fig, path, bbox_inches="tight")


def plot_credit_maps(maps: dict[str, Tensor], source: int, grid: int, path,
                     shares: dict[str, float] | None = None) -> None:
    """Credit maps (Figure C.1(a) style): one panel per condition, one shared square-root colour scale.

    maps: name -> (side, side) routing of the `source` region (averaged over clips and initializations);
    the outlined square is the source region; `shares` (same-region share over all 16 regions) are
    printed under the panels, as in the paper.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import PowerNorm
    from matplotlib.patches import Rectangle

    vmax = max(float(m.max()) for m in maps.values())
    norm = PowerNorm(gamma=0.5, vmin=0.0, vmax=vmax)
    fig, axes = plt.subplots(1, len(maps), figsize=(2.6 * len(maps), 2.9), squeeze=False)
    for ax, (name, m) in zip(axes[0], maps.items(), strict=True):
        side = m.shape[-1]
        s = side // grid
        im = ax.imshow(m.cpu().numpy(), cmap="magma", norm=norm)
        r, c = divmod(source, grid)
        ax.add_patch(Rectangle((c * s - 0.5, r * s - 0.5), s, s, fill=False, ec="cyan", lw=2))
        ax.set_title(name, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        if shares is not None and shares.get(name) is not None:
            ax.set_xlabel(f"share {shares[name]:.3f}", fontsize=9)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="credit p (sqrt scale)")
    _save_figure(fig, path)


def plot_region_matrices(mats: dict[str, Tensor], path, shares: dict[str, float] | None = None) -> None:
    """Region-to-region routing (Figure C.1(b) style): forecast regions as rows, input regions as columns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(mats), figsize=(2.8 * len(mats), 2.9), squeeze=False)
    for ax, (name, a) in zip(axes[0], mats.items(), strict=True):
        im = ax.imshow(a.cpu().numpy(), cmap="viridis", vmin=0.0, vmax=1.0)
        title = name if shares is None or shares.get(name) is None else f"{name}\nshare {shares[name]:.3f}"
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("input region", fontsize=8)
        ax.set_ylabel("forecast region", fontsize=8)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="A[i, s]")
    _save_figure(fig, path)
