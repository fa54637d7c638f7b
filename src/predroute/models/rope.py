"""1-D rotary positional embeddings (RoPE), Appendix F.3.

The rotation R(p) acts on pairs of query/key channels, so that
`(R(p_i) q)^T (R(p_j) k) = q^T R(p_j - p_i) k`: the positional part of an attention logit depends
only on the relative offset p_j - p_i. That is what makes the anchored special-token index N + i a
stable address to patch i (Appendix F, "What RoPE Anchoring Provides").
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor


def rope_angles(positions: Tensor, head_dim: int, base: float = 10000.0) -> tuple[Tensor, Tensor]:
    """positions (..., L) -> (cos, sin), each (..., L, head_dim // 2) float32.

    A batch of per-sample positions (B, L) (the VLA prefix, whose indices depend on each prompt's
    length) gives (B, L, head_dim // 2); index them as cos[:, None] to broadcast over heads."""
    if head_dim % 2:
        raise ValueError(f"RoPE needs an even head dimension, got {head_dim}")
    half = head_dim // 2
    freqs = base ** (-torch.arange(half, dtype=torch.float64, device=positions.device) / half)
    # Angles in float64 so large indices (the VLA's 512 + k) keep their precision before the cast.
    angles = positions.to(torch.float64)[..., None] * freqs
    return angles.cos().float(), angles.sin().float()


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate x (B, heads, L, head_dim) by the angles of its L positions; cos, sin (L, head_dim // 2)
    or, per sample, (B, 1, L, head_dim // 2).

    Channel k of the first half is paired with channel k of the second half ("rotate half").
    """
    x1, x2 = x.chunk(2, dim=-1)
    cos, sin = cos.to(x.dtype), sin.to(x.dtype)  # keep autocast's dtype (q, k and v must match)
    return torch.cat((x1 * cos - x2 * sin, x1 * sin + x2 * cos), dim=-1)



class FlatRope(NamedTuple):
    """`apply_rope`'s rotation as multipliers of whole projection rows (B, L, parts * heads * head_dim),
    laid out as the fused q/k projection lays out its heads: x * cos + swap_halves(x) * sin with
    cos = [cos | cos] and sin = [-sin | sin] per head. The same values bit for bit (a negation and the
    order of two addends are exact), in elementwise loops over whole rows instead of 16-channel pieces
    broadcast over heads: several times faster on a CPU (inference; training keeps `apply_rope`)."""

    cos: Tensor  # (B, L, parts * heads * head_dim)
    sin: Tensor
    half: int  # head_dim // 2


def flat_rope(cos: Tensor, sin: Tensor, heads: int) -> FlatRope:
    """Angles (B, 1, L, head_dim // 2), as per-sample `rope_angles` are indexed -> FlatRope for rows of
    `heads` heads (2 x heads rotates q and k of one fused projection together)."""
    c, s = cos[:, 0], sin[:, 0]
    return FlatRope(torch.cat((c, c), -1).repeat(1, 1, heads), torch.cat((-s, s), -1).repeat(1, 1, heads), c.shape[-1])


def apply_flat_rope(x: Tensor, rope: FlatRope) -> Tensor:
    """Rotate rows x (B, L, heads * head_dim) (a column slice is fine) -> a new contiguous tensor."""
    b, n, w = x.shape
    swapped = x.reshape(b, n, -1, 2, rope.half).flip(3).reshape(b, n, w)
    return (x * rope.cos).add_(swapped.mul_(rope.sin))
