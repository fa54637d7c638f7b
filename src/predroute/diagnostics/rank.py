"""Effective rank of token features (Appendix B.3, "Effective rank").

erank(Z) = exp(-sum_k p_k log p_k), p_k = sigma_k^2 / sum_j sigma_j^2, the sigma the singular values
of the mean-centered features. Ranks from different sample sizes are not comparable, so the sampled
rank always reports how many tokens it used; the paper's fixed sample is 8,192 tokens: 64 tokens
from each of 128 validation clips.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from predroute.data.schema import Episode
from predroute.errors import UserError


def effective_rank(features) -> float:
    """features: (n, d) -> exp of the entropy of the normalized squared singular values (float64).

    Zero-variance features (a constant matrix) have rank 0.
    """
    z = torch.as_tensor(features).to(torch.float64)
    z = z - z.mean(0, keepdim=True)
    s2 = torch.linalg.svdvals(z) ** 2
    total = s2.sum()
    if total <= 0:
        return 0.0
    p = s2 / total
    p = p[p > 0]
    return float(torch.exp(-(p * p.log()).sum()))


@dataclass(frozen=True)
class RankSample:
    """An effective rank together with the sample it came from."""

    rank: float  # effective rank of the sampled tokens
    n_tokens: int  # tokens used (n_clips * tokens_per_clip); ranks of other sample sizes differ
    n_clips: int  # clips the tokens came from
    tokens_per_clip: int  # tokens taken from each clip's grid

    def __str__(self) -> str:
        return (f"effective rank {self.rank:.2f} on {self.n_tokens} tokens "
                f"({self.tokens_per_clip} tokens x {self.n_clips} clips)")


def rank_clips(starts: np.ndarray, n_clips: int = 128, seed: int = 0) -> np.ndarray:
    """The fixed clip sample: n_clips of the clip starts (n, 2), drawn without replacement (seeded)
    and sorted; all of them when there are fewer."""
    if len(starts) <= n_clips:
        return np.asarray(starts)
    pick = np.random.default_rng(seed).choice(len(starts), size=n_clips, replace=False)
    return np.asarray(starts)[np.sort(pick)]


def sampled_rank(features: Tensor, tokens_per_clip: int = 64, seed: int = 0) -> RankSample:
    """features: (C, N, D) token grids of the sampled clips -> the rank of tokens_per_clip tokens of
    each clip (all N when N <= tokens_per_clip, else a seeded draw per clip)."""
    C, N, _ = features.shape
    if N > tokens_per_clip:
        g = torch.Generator().manual_seed(seed)
        idx = torch.stack([torch.randperm(N, generator=g)[:tokens_per_clip] for _ in range(C)])
        features = torch.gather(features, 1, idx[..., None].expand(-1, -1, features.shape[2]))
    k = features.shape[1]
    return RankSample(effective_rank(features.reshape(C * k, -1)), C * k, C, k)


def encoder_rank(encoder, episodes: Sequence[Episode], starts: np.ndarray, stream: str = "visual",
                 n_clips: int = 128, tokens_per_clip: int = 64, seed: int = 0,
                 batch_size: int = 64) -> RankSample:
    """Effective rank of one encoder stream ("visual" or "special") on the fixed sample of clips
    drawn from `starts` (n, 2) [episode_index, t], usually the validation clip starts."""
    from predroute.diagnostics.probes import extract_streams

    feats = extract_streams(encoder, episodes, rank_clips(starts, n_clips, seed), batch_size)
    if stream not in feats:
        raise UserError(f"stream={stream!r}: the encoder returned only {sorted(feats)}")
    return sampled_rank(feats[stream], tokens_per_clip, seed)
