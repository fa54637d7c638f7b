"""The controlled ViT and ForecastModel (Appendix B.1, C.2-C.4, F)."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest
import torch

from predroute.errors import UserError
from predroute.models.forecast import SMOKE_MODEL, ForecastModelConfig, build_model
from predroute.models.rope import apply_rope, rope_angles
from predroute.models.vit import VisionTransformer

TINY = ForecastModelConfig(image_size=16, patch_size=8, depth=1, width=16, heads=2, horizon=4)  # N = 4


def tiny(**kw) -> ForecastModelConfig:
    return dataclasses.replace(TINY, **kw)


def frames(n: int, size: int = 16, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def test_rope_logits_depend_only_on_relative_offset():
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(1, 1, 1, 8, generator=g), torch.randn(1, 1, 1, 8, generator=g)

    def logit(pq: int, pk: int) -> float:
        cq, sq = rope_angles(torch.tensor([pq]), 8)
        ck, sk = rope_angles(torch.tensor([pk]), 8)
        return float((apply_rope(q, cq, sq) * apply_rope(k, ck, sk)).sum())

    for offset in (-5, 0, 3, 70):
        ref = logit(0, offset)
        for start in (1, 17, 100):
            assert logit(start, start + offset) == pytest.approx(ref, abs=1e-5)
    assert abs(logit(0, 3) - logit(0, 4)) > 1e-3  # the offset itself does matter


def test_flat_rope_rotates_q_and_k_as_apply_rope_does_bit_for_bit():
    from predroute.models.rope import flat_rope
    from predroute.models.vit import rotated_heads

    g = torch.Generator().manual_seed(0)
    b, n, heads, dh = 3, 7, 4, 8
    qkv = torch.randn(b, n, 3 * heads * dh, generator=g)
    cos, sin = rope_angles(torch.randint(0, 600, (b, n), generator=g), dh)
    per_head = rotated_heads(qkv, heads, (cos[:, None], sin[:, None]))
    flat = rotated_heads(qkv, heads, flat_rope(cos[:, None], sin[:, None], 2 * heads))
    assert all(torch.equal(a, c) for a, c in zip(per_head, flat, strict=True))
    assert not torch.equal(per_head[0], rotated_heads(qkv, heads, None)[0])  # the rotation did something


def _readout_jacobian(model, final_norm: bool = False) -> torch.Tensor:  # (N, N, D, D): B_ij = dz_i / dv_j
    acts = torch.randn(1, model.cfg.num_patches, model.cfg.width, generator=torch.Generator().manual_seed(1))
    jac = torch.autograd.functional.jacobian(lambda a: model.readout_tokens(a, final_norm=final_norm), acts)
    return jac[0, :, :, 0].permute(0, 2, 1, 3)  # (N, D, N, D) -> (i, j, D, D)


def _zero_context(model) -> None:  # remove every contextual branch F / A of the residual blocks
    with torch.no_grad():
        for blk in model.encoder.visual.blocks:
            for lin in (blk.attn.proj, blk.mlp[2]):
                lin.weight.zero_()
                lin.bias.zero_()


def test_readout_jacobian_identity_term_eq_F5():
    eye = torch.eye(TINY.width)
    vis = build_model(tiny(interface="vision"), seed=0)
    sp = build_model(tiny(interface="special"), seed=0)
    b_vis, b_sp = _readout_jacobian(vis), _readout_jacobian(sp)
    n = TINY.num_patches
    for i in range(n):
        # vision: B_ii = I + J^F_ii, with a small contextual part at initialization
        assert (b_vis[i, i] - eye).norm() < 0.3 * eye.norm()
        # special: B_ii = J^A_ii only, no identity component
        assert b_sp[i, i].norm() < 0.3 * eye.norm()
    assert b_sp.abs().sum() > 0  # the attention-mediated route exists
    # Read after the final norm (the head's input), the identity route survives as the dominant
    # component of B_ii (cosine with I near 1); the special readout's B_ii has no such component.
    def identity_cosine(b: torch.Tensor) -> float:
        return float(torch.trace(b) / (b.norm() * eye.norm()))

    b_vis_n, b_sp_n = _readout_jacobian(vis, final_norm=True), _readout_jacobian(sp, final_norm=True)
    for i in range(n):
        assert identity_cosine(b_vis_n[i, i]) > 0.9
        assert abs(identity_cosine(b_sp_n[i, i])) < 0.3
    # With the contextual branches removed, exactly the identity route remains (vision) or nothing (special).
    _zero_context(vis)
    _zero_context(sp)
    expected = torch.einsum("ij,ab->ijab", torch.eye(n), eye)
    assert torch.equal(_readout_jacobian(vis), expected)
    assert torch.equal(_readout_jacobian(sp), torch.zeros_like(expected))


def test_forward_contract_and_input_formats():
    model = build_model(tiny(interface="special"), seed=0)
    o_t, o_th = frames(3), frames(3, seed=1)
    loss, d = model(o_t, o_th)
    assert d["per_target"].shape == (3, 4) and not d["per_target"].requires_grad
    assert torch.allclose(loss, d["per_target"].mean())
    as_float = torch.from_numpy(o_t).permute(0, 3, 1, 2).float() / 255
    assert torch.allclose(model.encode(o_t)["visual"], model.encode(as_float)["visual"], atol=1e-6)
    enc = model.encode(frames(2, size=32))  # area-resized to the model's own input size
    assert enc["visual"].shape == (2, 4, 16) and enc["special"].shape == (2, 4, 16)
    assert model.predict_residual(o_t).shape == model.target_features(o_t).shape == (3, 4, 16)
    maps = model.attention_maps(o_t)
    assert len(maps) == 1 and maps[0].shape == (3, 2, 8, 8)
    assert torch.allclose(maps[0].sum(-1), torch.ones(3, 2, 8))
    with pytest.raises(UserError):
        model.encode(np.zeros((2, 16, 16), dtype=np.uint8))


def test_target_encoder_receives_no_gradient():
    model = build_model(tiny(interface="vision"), seed=0)
    loss, _ = model(frames(2), frames(2, seed=1))
    loss.backward()
    target = list(model.target.parameters())
    assert target and all(not p.requires_grad and p.grad is None for p in target)
    assert all(p.grad is not None for p in model.encoder.visual.parameters())


def test_ema_update_matches_formula_bitwise():
    model = build_model(tiny(), seed=0)
    m = model.cfg.ema_momentum
    with torch.no_grad():
        for p in model.encoder.visual.parameters():
            p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
    expected = [pk.detach().clone().mul_(m).add_((1 - m) * pq.detach())
                for pk, pq in zip(model.target.parameters(), model.encoder.visual.parameters(), strict=True)]
    model.update_target()
    for got, want in zip(model.target.parameters(), expected, strict=True):
        assert torch.equal(got, want)


def test_build_is_deterministic_given_seed():
    a, b, c = (build_model(tiny(interface="aligned"), seed=s) for s in (3, 3, 4))
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k
    assert not torch.equal(a.encoder.visual.patch_embed.weight, c.encoder.visual.patch_embed.weight)


def test_aligned_gamma_zero_equals_special_model():
    special = build_model(tiny(interface="special"), seed=0)
    aligned = build_model(tiny(interface="aligned", gamma=0.5), seed=1)
    aligned.load_state_dict(special.state_dict())  # same weights
    o_t, o_th = frames(2), frames(2, seed=1)
    assert not torch.equal(aligned(o_t, o_th)[0], special(o_t, o_th)[0])  # the path is on
    aligned.interface_gamma = 0.0  # switched off at evaluation, no retraining
    assert torch.equal(aligned(o_t, o_th)[1]["per_target"], special(o_t, o_th)[1]["per_target"])
    assert torch.equal(aligned.predict_residual(o_t), special.predict_residual(o_t))
    with pytest.raises(UserError):
        special.interface_gamma = 1.0


def _encoder_map(model, acts, special):  # (L, L) head-0 attention of block 0 for given tokens
    out = model.encoder(acts, special, model.special_pos, None, need_weights=True)
    return out["attn"][0][0, 0]


def test_anchored_special_index_is_N_plus_i():
    cfg = tiny(interface="special", positions="rope", special_index="anchored", image_size=32)  # N = 16
    model = build_model(cfg, seed=0)
    n = cfg.num_patches
    assert torch.equal(model.special_pos, n + torch.arange(n))
    # Identical contents: the special->patch logits then depend on RoPE indices alone, so under
    # anchoring special i sees patch i + d exactly as special 0 sees patch d.
    acts = torch.randn(1, 1, 16, generator=torch.Generator().manual_seed(0)).expand(1, n, 16)
    special = torch.randn(1, 1, 16, generator=torch.Generator().manual_seed(1)).expand(1, n, 16)
    probs = _encoder_map(model, acts, special)[n:, :n]  # special rows, patch columns
    for i in range(1, n):
        torch.testing.assert_close(probs[i, i:], probs[0, : n - i] * (probs[i, i:].sum() / probs[0, : n - i].sum()))
    shared = build_model(dataclasses.replace(cfg, special_index="learned"), seed=0)
    assert torch.equal(shared.special_pos, torch.full((n,), n))
    rows = _encoder_map(shared, acts, special)[n:, :n]
    assert torch.allclose(rows, rows[:1].expand_as(rows))  # unindexed: no per-token address


@pytest.mark.parametrize("kw", [dict(interface="vision"), dict(interface="special", untied=True, positions="rope"),
                                dict(interface="aligned")])
def test_native_routes_never_touch_the_routing_operators(monkeypatch, kw):
    monkeypatch.setitem(sys.modules, "predroute.routing", None)  # any import of the operators fails
    model = build_model(tiny(**kw), seed=0)
    loss, _ = model(frames(2), frames(2, seed=1))
    loss.backward()
    model.attention_maps(frames(2))


@pytest.mark.parametrize("kw, exact", [
    # tied streams: the native model runs one fused [V; S] sequence, the routed one two attention
    # calls over the same keys, so the fp32 kernels may round the last bit differently
    (dict(interface="special", attn_route="block"), False),
    (dict(interface="special", attn_route="shuffle", positions="rope", special_index="anchored"), False),
    # the same kernels with and without the hook: bit for bit
    (dict(interface="special", attn_route="block", untied=True), True),
    (dict(interface="special", attn_route="shuffle", untied=True, isolate_special=True), True),
    (dict(interface="vision", readout_route="pool1"), True),
    (dict(interface="aligned", readout_route="shuffle", image_size=32), True),
])
def test_routes_change_only_the_backward(kw, exact):
    routed = build_model(tiny(**kw), seed=0)
    native = build_model(tiny(**{**kw, "attn_route": "native", "readout_route": "native"}), seed=0)
    size = routed.cfg.image_size
    o_t, o_th = frames(2, size), frames(2, size, seed=1)
    (loss_r, d_r), (loss_n, d_n) = routed(o_t, o_th), native(o_t, o_th)
    if exact:
        assert torch.equal(d_r["per_target"], d_n["per_target"])
    else:
        torch.testing.assert_close(d_r["per_target"], d_n["per_target"], rtol=0, atol=1e-6)
    loss_r.backward()
    loss_n.backward()
    g_r, g_n = (m.encoder.visual.patch_embed.weight.grad for m in (routed, native))
    assert not torch.allclose(g_r, g_n)  # ... while the credit reaching the visual stream changes


def test_untied_visual_stream_is_its_own_vit_and_block_leaves_it_untrained():
    cfg = tiny(interface="special", untied=True, positions="rope", special_index="anchored")
    model = build_model(cfg, seed=0)
    vit = VisionTransformer(16, 8, 1, 16, 2, "rope")
    vit.load_state_dict(model.encoder.visual.state_dict())
    x = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    assert torch.equal(model.encode(x)["visual"], vit(x))
    maps = model.attention_maps(x)[0]
    assert maps[:, :, :4, 4:].abs().sum() == 0  # patch queries never read special tokens

    def visual_grad(route: str) -> float:
        m = build_model(dataclasses.replace(cfg, attn_route=route), seed=0)
        m(frames(2), frames(2, seed=1))[0].backward()
        return sum(float(p.grad.abs().sum()) for p in m.encoder.visual.parameters() if p.grad is not None)

    assert visual_grad("native") > 0
    assert visual_grad("block") == 0.0  # returned attention credit is the visual stream's only signal


def test_one_permutation_per_forward_shared_by_all_blocks(monkeypatch):
    import predroute.routing as routing

    seen = []
    real = routing.route
    monkeypatch.setattr(routing, "route", lambda x, mode, perm=None: seen.append(perm) or real(x, mode, perm))
    model = build_model(tiny(interface="special", attn_route="shuffle", depth=3), seed=0)
    model(frames(2), frames(2, seed=1))
    first, seen[:] = list(seen), []
    model(frames(2), frames(2, seed=1))
    assert len(first) == 3 and all(p is first[0] for p in first)
    assert first[0].shape == (2, 4) and not torch.equal(first[0], seen[0])  # a new draw every step


def test_credit_terms_acts_are_first_block_input():
    model = build_model(tiny(interface="vision", image_size=32), seed=0)
    o_t, o_th = frames(2, 32), frames(2, 32, seed=1)
    acts, per_target = model.credit_terms(o_t, o_th)
    x = torch.from_numpy(o_t).permute(0, 3, 1, 2).float() / 255
    assert torch.equal(acts, model.encoder.visual.embed(x))
    assert per_target.shape == (2, 16) and per_target.requires_grad
    (grad,) = torch.autograd.grad(per_target[:, 5].sum(), acts)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    # the same-position route at initialization: target 5's credit lands mostly on patch 5
    assert int(grad.norm(dim=-1).argmax(dim=1)[0]) == 5


def test_smoke_preset_trains_a_step():
    model = build_model(dataclasses.replace(SMOKE_MODEL, interface="special"), seed=0)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    o_t, o_th = frames(4, 32), frames(4, 32, seed=1)
    before = float(model(o_t, o_th)[0].detach())
    for _ in range(3):
        loss, _ = model(o_t, o_th)
        opt.zero_grad()
        loss.backward()
        opt.step()
        model.update_target()
    assert float(model(o_t, o_th)[0].detach()) < before


def test_config_validation_names_the_field():
    with pytest.raises(UserError, match="special_index"):
        tiny(interface="special", special_index="anchored")  # anchored needs RoPE
    with pytest.raises(UserError, match="attn_route"):
        tiny(interface="vision", attn_route="block")
    with pytest.raises(UserError, match="interface"):
        tiny(interface="query")


def test_cpu_chunking_matches_the_whole_batch():
    cfg = tiny(interface="special", attn_route="shuffle", image_size=32)  # 16 patches + 16 special tokens
    whole, chunked = build_model(cfg, seed=0), build_model(cfg, seed=0)
    whole.cpu_chunk_tokens, chunked.cpu_chunk_tokens = 0, 64  # 2 samples per chunk
    o_t, o_th = frames(5, 32), frames(5, 32, seed=1)
    (lw, dw), (lc, dc) = whole(o_t, o_th), chunked(o_t, o_th)
    torch.testing.assert_close(dc["per_target"], dw["per_target"])
    lw.backward()
    lc.backward()
    for pw, pc in zip(whole.parameters(), chunked.parameters(), strict=True):
        if pw.grad is not None:
            torch.testing.assert_close(pc.grad, pw.grad, rtol=1e-4, atol=1e-7)
    acts, per_target = chunked.credit_terms(o_t, o_th)
    (g,) = torch.autograd.grad(per_target[4].sum(), acts)  # the last chunk's credit reaches acts
    assert g[4].abs().sum() > 0 and g[:4].abs().sum() == 0  # ... and only its own sample


def _reference_block(blk, x, rope):
    """Block.forward written out of place, heads split from a permuted view (the textbook form)."""
    b, n, d = x.shape
    q, k, v = blk.attn.qkv(blk.norm1(x)).view(b, n, 3, blk.attn.heads, -1).permute(2, 0, 3, 1, 4).unbind(0)
    if rope is not None:
        q, k = apply_rope(q, *rope), apply_rope(k, *rope)
    o = torch.nn.functional.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d)
    x = x + blk.attn.proj(o)
    return x + blk.mlp(blk.norm2(x))


@pytest.mark.parametrize("positions", ["learned", "rope"])
def test_block_in_place_residuals_change_no_value_or_gradient(positions):
    # Block writes its residual sums (and, without autograd, the GELU) in place and splits heads so
    # that the backward copies once: bit for bit the out-of-place computation, forward and backward
    vit = VisionTransformer(16, 4, depth=1, width=32, heads=2, positions=positions)
    torch.manual_seed(0)
    for p in vit.parameters():  # non-trivial biases and norms, so every term carries a gradient
        p.data.add_(0.1 * torch.randn_like(p))
    blk, rope = vit.blocks[0], vit.rope(torch.arange(16))
    x = torch.randn(3, 16, 32)
    g_out = torch.randn(3, 16, 32)
    grads = []
    for fn in (blk, lambda x_, r: _reference_block(blk, x_, r)):
        xi = x.clone().requires_grad_(True)
        out = fn(xi, rope)
        params = list(blk.parameters())
        grads.append((out.detach(), *torch.autograd.grad(out, [xi, *params], g_out)))
    for got, want in zip(*grads, strict=True):
        assert torch.equal(got, want)
    with torch.no_grad():
        assert torch.equal(blk(x, rope), grads[1][0])  # the no-grad path gives the same values


def test_patch_embedding_is_the_stride_p_convolution_for_either_pixel_layout():
    vit = VisionTransformer(16, 4, depth=1, width=8, heads=2, positions="rope")
    torch.manual_seed(0)
    vit.patch_embed.bias.data.normal_()
    x = torch.rand(2, 3, 16, 16)
    conv = torch.nn.functional.conv2d(x, vit.patch_embed.weight.view(8, 3, 4, 4), vit.patch_embed.bias, stride=4)
    want = conv.flatten(2).transpose(1, 2)  # (B, N, D), patches in raster order
    got = vit.embed(x)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    # channels-last pixels (uint8 frames converted by as_float_images) give the same values bit for bit
    assert torch.equal(vit.embed(x.contiguous(memory_format=torch.channels_last)), got)
    (g,) = torch.autograd.grad(vit.embed(x).pow(2).sum(), vit.patch_embed.weight)
    (g_conv,) = torch.autograd.grad(
        torch.nn.functional.conv2d(x, vit.patch_embed.weight.view(8, 3, 4, 4), vit.patch_embed.bias, stride=4)
        .pow(2).sum(), vit.patch_embed.weight)
    torch.testing.assert_close(g, g_conv, rtol=1e-4, atol=1e-6)
