"""int8 inference of a policy (`predroute.policies.quantize`, issue 14's speed lever): exact integer
products, per-token scales that make a result independent of its batch, the compiled kernels equal to
the eager ones, and a quantized copy that acts like its fp32 policy without touching it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from predroute.errors import UserError
from predroute.models.vit import Linear
from predroute.policies.config import PolicyConfig
from predroute.policies.model import build_policy
from predroute.policies.quantize import (
    ACT_MAX,
    WEIGHT_MAX,
    Int8Linear,
    int8_linear,
    int8_linear_eager,
    quantize_rows,
    quantized,
)


def test_quantize_rows_scales_each_row_by_its_own_maximum():
    x = torch.tensor([[1.0, -2.0, 0.5], [0.0, 0.0, 0.0], [300.0, 10.0, -150.0]])
    q, scale = quantize_rows(x)
    assert q.dtype == torch.int8
    np.testing.assert_array_equal(q.abs().amax(1).numpy(), [ACT_MAX, 0, ACT_MAX])  # every nonzero row uses the range
    np.testing.assert_allclose(scale[:, 0].numpy(), [2 / ACT_MAX, 0, 300 / ACT_MAX])
    assert torch.equal(quantize_rows(-x)[0], -q)  # symmetric
    np.testing.assert_allclose((q * scale).numpy(), x.numpy(), atol=float(scale.max()) / 2 + 1e-6)


def test_integer_products_are_exact_at_the_extremes_of_both_ranges():
    """The ranges the module uses never saturate the CPU's int8 kernel: every product entry at its largest
    magnitude (|q_x| = 127 against |q_w| = 63 over the whole reduction) equals the exact product."""
    g = torch.Generator().manual_seed(0)
    signs = lambda *s: torch.randint(0, 2, s, generator=g) * 2 - 1  # noqa: E731
    a = (signs(64, 512) * ACT_MAX).to(torch.int8)
    b = (signs(512, 96) * WEIGHT_MAX).to(torch.int8)
    b[:, 0] = WEIGHT_MAX  # a column whose sums reach the bound
    a[0] = ACT_MAX
    exact = a.double() @ b.double()
    assert torch.equal(torch._int_mm(a, b).double(), exact)
    assert exact.abs().max() == 512 * ACT_MAX * WEIGHT_MAX


def test_int8_linear_tracks_fp32_and_is_independent_of_the_other_rows():
    torch.manual_seed(0)
    lin = Linear(96, 288)
    q = Int8Linear(lin)
    x = torch.randn(40, 7, 96)
    with torch.inference_mode():
        ref, out = lin(x), q(x)
        assert out.shape == ref.shape
        rel = (out - ref).norm() / ref.norm()
        assert 0 < rel < 0.02  # quantized, and close
        # a row alone gives the same bits as inside the batch (a per-tensor scale would not)
        x2 = x.clone()
        x2[1:] *= 50  # the other rows' magnitudes change
        assert torch.equal(q(x2)[0], out[0])
        # rows(start): the qkv projection's key/value channels only
        assert torch.equal(q.rows(x, 96), out[..., 96:])
        np.testing.assert_allclose(lin.rows(x, 96).numpy(), ref[..., 96:].numpy(), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("shape", [(1, 96, 288), (16, 128, 384), (153, 512, 128), (1600, 384, 96)])
def test_the_compiled_projection_equals_the_eager_one_bit_for_bit(shape):
    r, k, n = shape
    torch.manual_seed(r)
    q = Int8Linear(Linear(k, n))
    x = torch.randn(r, k) * 3
    with torch.inference_mode():
        assert torch.equal(int8_linear(x, q.qweight, q.scale, q.bias), int8_linear_eager(x, q.qweight, q.scale, q.bias))


def _policy(**kw):
    cfg = PolicyConfig(image_size=32, patch_size=8, vision_depth=2, vision_width=32, vision_heads=2, width=32,
                       depth=2, heads=2, expert_width=32, head_hidden=32, action_horizon=4, num_steps=3,
                       max_lang=8, **kw)
    model = build_policy(cfg, seed=0).eval()
    with torch.no_grad():  # trained-looking weights (init is near zero; a zero map quantizes exactly)
        g = torch.Generator().manual_seed(1)
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)
    return model


def _inputs(cfg, b=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (b, 32, 32, 3), generator=g, dtype=torch.uint8)
    wrist = torch.randint(0, 256, (b, 32, 32, 3), generator=g, dtype=torch.uint8)
    tokens = torch.randint(2, cfg.vocab_size, (b, cfg.max_lang), generator=g)
    tokens[:, 5:] = 0
    state = torch.randn(b, cfg.state_inputs, generator=g)
    noise = torch.randn(b, cfg.action_horizon, cfg.action_dim, generator=g)
    return images, tokens, state, noise, wrist


def test_a_quantized_policy_acts_like_its_fp32_policy_and_leaves_it_untouched():
    model = _policy()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    q = quantized(model)
    n = sum(isinstance(m, Int8Linear) for m in q.modules())
    assert n == 4 * (model.cfg.vision_depth + 2 * model.cfg.depth)  # every block's four projections
    assert not any(isinstance(m, Int8Linear) for m in model.modules())
    images, tokens, state, noise, wrist = _inputs(model.cfg)
    ref = model.sample_actions(images, tokens, state, noise, wrist)
    out = q.sample_actions(images, tokens, state, noise, wrist)
    assert not torch.equal(out, ref)  # the int8 path really ran
    assert (out - ref).abs().max() < 0.05 * ref.abs().max()
    # one episode alone: the same bits as in its batch
    one = q.sample_actions(images[2:3], tokens[2:3], state[2:3], noise[2:3], wrist[2:3])
    assert torch.equal(one[0], out[2])
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())


def test_quantized_refuses_a_model_off_the_cpu():
    with pytest.raises(UserError, match="int8: runs on the CPU.*on meta"):
        quantized(_policy().to("meta"))
