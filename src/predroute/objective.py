"""The motion-weighted forecast loss L_fut (eq. 1; Table B.1 "Loss"; Appendix F.1).

Per-target loss, for sample b and target i with predicted residual r^_bi and target r_bi (Dt dims):

    w_bi = ||r_bi||_2 / (mean_j ||r_bj||_2 + eps)        (per sample b, mean over its N targets)
    l_bi = w_bi * mean_d (r^_bid - r_bid)^2
    L_fut = mean_{b,i} l_bi

The weights are the "normalized norm of each target residual": a function of the stop-gradient
target only (no gradient flows through w). Why this normalization:
- per sample, mean weight 1: the weights only redistribute a clip's loss toward the patches that
  change (the moving arm and object) and away from the static background, without changing the
  overall loss scale when the whole residual grows or shrinks (an EMA target drifts in scale during
  training; a frozen teacher has its own scale);
- per sample rather than per batch: a clip's weights do not depend on which other clips share its
  batch, so the loss is the same whether a global batch runs in one process or is split over DDP
  ranks, and a near-static clip is not drowned by a high-motion one;
- eps = 1e-6 (absolute, in target units): a clip whose residual is exactly zero gets weight 0
  everywhere instead of 0/0. It is far below the residual norms of either target family (the EMA
  encoder's final LayerNorm gives O(1) features; the PCA teacher has unit mean variance).
Squared error is averaged over the Dt feature dims so the loss scale does not depend on the target
dimension (the EMA target has D = width, the PCA teacher Dt = target_dim).
"""

from __future__ import annotations

from torch import Tensor


def motion_weights(r: Tensor, eps: float = 1e-6) -> Tensor:
    """w (B, N) = ||r_i|| / (mean_j ||r_j|| + eps) per sample, from targets r (B, N, Dt); no graph."""
    norms = r.detach().norm(dim=-1)
    return norms / (norms.mean(dim=1, keepdim=True) + eps)


def forecast_loss(r_hat: Tensor, r: Tensor, eps: float = 1e-6) -> tuple[Tensor, Tensor]:
    """r_hat, r (B, N, Dt) -> (L_fut scalar, per-target losses l (B, N), still in the graph)."""
    per_target = motion_weights(r, eps) * (r_hat - r.detach()).pow(2).mean(dim=-1)
    return per_target.mean(), per_target
