"""Prediction interfaces: readout sites, position schemes, head (Sections 3.2, 4; Appendix B.1, C.2, F.3)."""

from __future__ import annotations

import sys

import pytest
import torch

from predroute.errors import UserError
from predroute.interfaces import PredictionInterface, special_positions


def tokens(*shape: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


def test_readout_sites_follow_their_equations():
    v, s = tokens(2, 4, 8), tokens(2, 4, 8, seed=1)
    vis = PredictionInterface("vision", 4, 8, 5)
    assert torch.equal(vis.readout_tokens(v, None), v)  # z_i = v~_i
    sp = PredictionInterface("special", 4, 8, 5)
    p = sp.position_query
    assert torch.equal(sp.readout_tokens(v, s), s + p)  # z_i = s~_i + p_i: no visual term
    al = PredictionInterface("aligned", 4, 8, 5, gamma=0.2)
    al.load_state_dict(sp.state_dict())
    torch.testing.assert_close(al.readout_tokens(v, s), s + p + 0.2 * v)  # + gamma v~_i
    al.gamma = 0.0  # path off at evaluation
    assert torch.equal(al(v, s), sp(v, s))
    with pytest.raises(ValueError):
        sp.readout_tokens(v, None)
    with pytest.raises(UserError):
        PredictionInterface("query", 4, 8, 5)


def test_special_readout_ignores_visual_tokens():
    sp = PredictionInterface("special", 4, 8, 5)
    v = tokens(1, 4, 8).requires_grad_(True)
    out = sp(v, tokens(1, 4, 8, seed=1))
    assert torch.autograd.grad(out.sum(), v, allow_unused=True)[0] is None


def test_head_is_tokenwise_layernorm_then_linear():
    head = PredictionInterface("vision", 6, 8, 3).head
    z = tokens(2, 6, 8)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    assert torch.equal(head(z)[:, perm], head(z[:, perm]))  # token-wise: no mixing across tokens
    ln = torch.nn.functional.layer_norm(z, (8,), head.norm.weight, head.norm.bias)
    torch.testing.assert_close(head(z), ln @ head.linear.weight.T + head.linear.bias)
    mlp = PredictionInterface("special", 6, 8, 3, head_hidden=32).head  # the VLA's MLP head variant
    assert mlp(z).shape == (2, 6, 3) and torch.equal(mlp(z)[:, perm], mlp(z[:, perm]))


def test_special_position_schemes():
    assert torch.equal(special_positions("anchored", 4, 64), 64 + torch.arange(4))  # index N + i
    # native cumulative indexing after a prompt (VLA prefix: D + n_lang + i); anchored stays at D + i
    assert torch.equal(special_positions("native", 3, 512, native_start=512 + 9), torch.tensor([521, 522, 523]))
    assert torch.equal(special_positions("anchored", 3, 512), torch.tensor([512, 513, 514]))
    assert torch.equal(special_positions("learned", 3, 16), torch.tensor([16, 16, 16]))  # no per-token address
    with pytest.raises(UserError):
        special_positions("cumulative", 3, 16)


def test_native_readout_route_is_the_plain_computation(monkeypatch):
    monkeypatch.setitem(sys.modules, "predroute.routing", None)  # importing the operators would fail
    al = PredictionInterface("aligned", 4, 8, 5, gamma=1.0)
    v, s = tokens(2, 4, 8), tokens(2, 4, 8, seed=1)
    assert torch.equal(al.readout_tokens(v, s, "native"), s + al.position_query + v)


def test_readout_route_changes_only_the_backward():
    vis = PredictionInterface("vision", 4, 8, 5)
    v = tokens(1, 4, 8).requires_grad_(True)
    native = vis(v, None)
    blocked = vis(v, None, readout_route="block")
    assert torch.equal(native, blocked)
    (g,) = torch.autograd.grad(blocked.sum(), v)
    assert torch.equal(g, torch.zeros_like(g))
    (g_native,) = torch.autograd.grad(native.sum(), v)
    assert g_native.abs().sum() > 0
