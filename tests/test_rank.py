"""Effective rank (Appendix B.3): known spectra, centering, and the fixed token sample."""

import math

import numpy as np
import pytest
import torch

from predroute.data.schema import Episode
from predroute.diagnostics.rank import RankSample, effective_rank, encoder_rank, rank_clips, sampled_rank


def _with_spectrum(singular_values, n=200, seed=0):
    """An (n, d) matrix with zero column means and exactly these singular values, plus a constant
    offset per column that centering must remove."""
    g = torch.Generator().manual_seed(seed)
    d = len(singular_values)
    a = torch.randn(n, d, generator=g, dtype=torch.float64)
    u, _ = torch.linalg.qr(a - a.mean(0))  # orthonormal, zero-mean columns
    v, _ = torch.linalg.qr(torch.randn(d, d, generator=g, dtype=torch.float64))
    offset = torch.randn(1, d, generator=g, dtype=torch.float64) * 5
    return u @ torch.diag(torch.tensor(singular_values, dtype=torch.float64)) @ v.T + offset


def test_isotropic_features_have_their_dimension():
    assert effective_rank(_with_spectrum([3.0] * 12)) == pytest.approx(12.0, abs=1e-9)


def test_rank_one_and_two_equal_singular_values():
    assert effective_rank(_with_spectrum([4.0, 0.0, 0.0, 0.0])) == pytest.approx(1.0, abs=1e-9)
    assert effective_rank(_with_spectrum([2.0, 2.0, 0.0, 0.0, 0.0])) == pytest.approx(2.0, abs=1e-9)


def test_unequal_spectrum_matches_the_entropy_formula():
    p = np.array([4.0, 1.0]) / 5.0  # sigma = (2, 1)
    expected = math.exp(-(p * np.log(p)).sum())
    assert effective_rank(_with_spectrum([2.0, 1.0, 0.0])) == pytest.approx(expected, abs=1e-9)
    assert 1.0 < expected < 2.0


def test_centering_removes_a_shared_offset_and_constant_is_zero():
    # Without centering, the offset row would add a dominant direction (rank would drop toward 1).
    z = _with_spectrum([1.0] * 6)
    assert effective_rank(z + 100.0) == pytest.approx(6.0, abs=1e-6)
    assert effective_rank(np.ones((10, 4))) == 0.0


def test_sampled_rank_reports_tokens_and_is_seeded():
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(20, 100, 8, generator=g)
    a, b = sampled_rank(feats, tokens_per_clip=64, seed=3), sampled_rank(feats, tokens_per_clip=64, seed=3)
    assert (a.n_tokens, a.n_clips, a.tokens_per_clip) == (20 * 64, 20, 64)
    assert a == b
    assert "1280 tokens" in str(a)
    small = sampled_rank(feats[:, :16], tokens_per_clip=64)  # fewer tokens than asked: all of them
    assert small.n_tokens == 20 * 16


def test_rank_clips_draws_a_fixed_distinct_sample():
    starts = np.stack([np.repeat(np.arange(10), 50), np.tile(np.arange(50), 10)], 1)
    a = rank_clips(starts, 128, seed=0)
    assert len(a) == 128 and len({tuple(r) for r in a}) == 128
    assert np.array_equal(a, rank_clips(starts, 128, seed=0))
    assert not np.array_equal(a, rank_clips(starts, 128, seed=1))
    assert len(rank_clips(starts[:30], 128)) == 30


class _GridEncoder:
    """encode() returns a token grid whose rank we know: token j of every clip is e_{j mod 4}. The four
    equally frequent one-hot vectors, once centered, span 3 directions with equal singular values."""

    def encode(self, images):
        grid = torch.zeros(len(images), 16, 4, dtype=torch.float64)
        for j in range(16):
            grid[:, j, j % 4] = 1.0
        return {"visual": grid, "special": None}


def test_encoder_rank_on_a_known_grid():
    frames = np.zeros((30, 8, 8, 3), np.uint8)
    frames[:, 0, 0, 0] = np.arange(30)
    ep = Episode(agentview=frames, actions=np.zeros((30, 7), np.float32), instruction="", task_id=0)
    starts = np.stack([np.zeros(30, np.int64), np.arange(30)], 1)
    out = encoder_rank(_GridEncoder(), [ep], starts, n_clips=10, tokens_per_clip=16)
    assert isinstance(out, RankSample) and out.n_tokens == 160
    assert out.rank == pytest.approx(3.0, abs=1e-9)
