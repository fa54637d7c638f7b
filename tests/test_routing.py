"""Backward-only routing operators (Appendix C.3, C.4): forward untouched, backward as specified."""

import pytest
import torch

from predroute.routing import ROUTES, draw_permutation, pool_gradient, route


def _x(b=3, n=64, d=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, n, d, generator=g, dtype=torch.float64).requires_grad_(True)


def _grad_through(mode, x, upstream, perm=None):
    (g,) = torch.autograd.grad(route(x, mode, perm), x, upstream)
    return g


@pytest.mark.parametrize("mode", ROUTES)
def test_forward_is_bit_identical(mode):
    x = _x()
    perm = draw_permutation(3, 64, torch.Generator().manual_seed(1))
    y = route(x, mode, perm)
    assert torch.equal(y, x)
    assert y.data_ptr() == x.data_ptr()  # no copy either
    # downstream computation is unchanged too
    w = torch.randn(5, 7, dtype=torch.float64)
    assert torch.equal(y @ w, x @ w)


def test_native_gradient_unchanged_and_block_zero():
    x = _x()
    up = torch.randn_like(x)
    assert torch.equal(_grad_through("native", x, up), up)
    g = _grad_through("block", x, up)
    assert g.shape == x.shape and torch.count_nonzero(g) == 0


def test_block_reaches_upstream_parameters_as_exact_zero():
    lin = torch.nn.Linear(5, 5).double()
    x = _x()
    loss = route(lin(x), "block").pow(2).sum()
    loss.backward()
    assert lin.weight.grad is not None and torch.count_nonzero(lin.weight.grad) == 0


def test_shuffle_permutes_gradient_rows_exactly():
    x = _x(b=4, n=16)
    perm = draw_permutation(4, 16, torch.Generator().manual_seed(3))
    up = torch.randn_like(x)
    g = _grad_through("shuffle", x, up, perm)
    for b in range(4):
        for j in range(16):
            assert torch.equal(g[b, perm[b, j]], up[b, j])
    # values preserved: same multiset of rows, same norm
    assert torch.allclose(g.norm(), up.norm())


def test_draw_permutation_is_a_seeded_permutation_per_sample():
    p1 = draw_permutation(6, 64, torch.Generator().manual_seed(0))
    p2 = draw_permutation(6, 64, torch.Generator().manual_seed(0))
    assert p1.dtype == torch.long and p1.shape == (6, 64)
    assert torch.equal(p1, p2)
    assert torch.equal(p1.sort(dim=1).values, torch.arange(64).expand(6, 64))
    assert len({tuple(r.tolist()) for r in p1}) == 6  # a different permutation per sample


@pytest.mark.parametrize("mode,grid", [("pool16", 4), ("pool4", 2), ("pool1", 1)])
def test_pool_constant_within_regions_and_keeps_sample_norm(mode, grid):
    x = _x(b=3, n=64)
    up = torch.randn_like(x)
    up[1] *= 10.0  # samples of different scale: the norm must be matched per sample, not per batch
    g = _grad_through(mode, x, up)
    assert torch.allclose(g.flatten(1).norm(dim=1), up.flatten(1).norm(dim=1), rtol=1e-12)
    s = 8 // grid  # patches per region side on the 8x8 grid
    cells = g.reshape(3, grid, s, grid, s, 5)
    assert torch.allclose(cells, cells[:, :, :1, :, :1].expand_as(cells), rtol=0, atol=1e-12)
    # direction within each region is the regional mean of the upstream gradient
    mean = up.reshape(3, grid, s, grid, s, 5).mean(dim=(2, 4))
    ratio = cells[:, :, 0, :, 0] / mean
    assert torch.allclose(ratio, ratio[:, :1, :1, :1].expand_as(ratio), rtol=1e-9)


def test_pool16_on_4x4_grid_is_identity_and_zero_stays_zero():
    up = torch.randn(2, 16, 3, dtype=torch.float64)
    assert torch.allclose(pool_gradient(up, 4), up)  # one patch per region: nothing to average
    assert torch.count_nonzero(pool_gradient(torch.zeros(2, 16, 3), 2)) == 0


@pytest.mark.parametrize("mode", ROUTES)
def test_batched_backward_matches_loop(mode):
    """The credit diagnostics differentiate through routes with is_grads_batched (vmap)."""
    x = _x(b=2, n=64)
    perm = draw_permutation(2, 64, torch.Generator().manual_seed(5))
    ups = torch.randn(4, *x.shape, dtype=torch.float64)
    (batched,) = torch.autograd.grad(route(x, mode, perm), x, ups, is_grads_batched=True)
    loop = torch.stack([_grad_through(mode, x, u, perm) for u in ups])
    assert torch.allclose(batched, loop, rtol=1e-12, atol=1e-12)


def test_bad_arguments_are_named():
    x = _x(n=60)
    with pytest.raises(ValueError, match="unknown mode"):
        route(x, "pool9")
    with pytest.raises(ValueError, match="perm"):
        route(x, "shuffle")
    with pytest.raises(ValueError, match="square grid"):
        route(x, "pool16")
