"""1-D rotary positional embeddings (RoPE), Appendix F.3.

The rotation R(p) acts on pairs of query/key channels, so that
`(R(p_i) q)^T (R(p_j) k) = q^T R(p_j - p_i) k`: the positional part of an attention logit depends
only on the relative offset p_j - p_i. That is what makes the anchored special-token index N + i a
stable address to patch i (Appendix F, "What RoPE Anchoring Provides").
"""

from __future__ import annotations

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
