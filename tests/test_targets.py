"""Targets and the motion-weighted loss (Section 3.1; Appendix B.1, B.4)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
import torch.nn as nn
from safetensors.torch import save_file

from predroute.errors import UserError
from predroute.models.forecast import ForecastModelConfig, build_model
from predroute.objective import forecast_loss, motion_weights
from predroute.targets import area_pool_tokens, ema_update_, region_index, region_pool, residual_target

TINY = ForecastModelConfig(image_size=16, patch_size=8, depth=1, width=16, heads=2, horizon=4)  # 2x2 grid


def frames(n: int, size: int = 16, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def test_residual_target_is_stop_gradient_difference():
    y_t = torch.randn(2, 4, 3, requires_grad=True)
    y_th = torch.randn(2, 4, 3, requires_grad=True)
    r = residual_target(y_t, y_th)
    assert not r.requires_grad and torch.equal(r, (y_th - y_t).detach())


def test_ema_update_formula_on_plain_tensors():
    g = torch.Generator().manual_seed(0)
    target = [torch.randn(5, 3, generator=g), torch.randn(7, generator=g)]
    online = [torch.randn(5, 3, generator=g, requires_grad=True), torch.randn(7, generator=g, requires_grad=True)]
    want = [pk.clone().mul_(0.9).add_((1 - 0.9) * pq.detach()) for pk, pq in zip(target, online, strict=True)]
    ema_update_(target, online, 0.9)
    assert all(torch.equal(a, b) for a, b in zip(target, want, strict=True))
    ema_update_(target, online, 1.0)  # m = 1 freezes the target
    assert all(torch.equal(a, b) for a, b in zip(target, want, strict=True))


def test_area_pool_and_region_pool():
    grid4 = torch.arange(2 * 3 * 4 * 4, dtype=torch.float32).reshape(2, 3, 4, 4)
    pooled = area_pool_tokens(grid4, 2)  # (B, 4, C)
    assert pooled.shape == (2, 4, 3)
    assert torch.allclose(pooled[:, 0], grid4[:, :, :2, :2].mean(dim=(2, 3)))
    tokens = grid4.flatten(2).transpose(1, 2)  # (B, 16, C), row-major
    with_cls = torch.cat((torch.full((2, 1, 3), 1e6), tokens), dim=1)
    assert torch.equal(area_pool_tokens(with_cls, 2), pooled)  # the class token is dropped
    assert area_pool_tokens(torch.randn(1, 768, 14, 14), 8).shape == (1, 64, 768)  # SigLIP 14x14 -> 8x8
    idx = region_index(4, 4)
    assert idx.tolist() == [0, 0, 1, 1, 0, 0, 1, 1, 2, 2, 3, 3, 2, 2, 3, 3]
    reg = region_pool(tokens, 4)
    for r in range(4):
        assert torch.allclose(reg[:, r], tokens[:, idx == r].mean(dim=1))
    assert torch.allclose(region_pool(tokens, 4), pooled)
    with pytest.raises(UserError):
        area_pool_tokens(torch.randn(1, 15, 3), 2)


def test_motion_weights_are_normalized_per_sample():
    g = torch.Generator().manual_seed(0)
    r = torch.randn(3, 6, 4, generator=g) * torch.tensor([1.0, 10.0, 0.01]).view(3, 1, 1)
    w = motion_weights(r)
    torch.testing.assert_close(w.mean(dim=1), torch.ones(3), atol=1e-3, rtol=0)  # mean weight 1 per clip
    norms = r.norm(dim=-1)
    torch.testing.assert_close(w, norms / (norms.mean(dim=1, keepdim=True) + 1e-6))
    assert torch.equal(motion_weights(torch.zeros(1, 6, 4)), torch.zeros(1, 6))  # static clip: no NaN
    r_hat = torch.randn(3, 6, 4, generator=g, requires_grad=True)
    loss, per = forecast_loss(r_hat, r)
    torch.testing.assert_close(per, w * ((r_hat - r) ** 2).mean(-1))
    # per-sample normalization: the loss of a batch is the mean of the losses of its halves (DDP split)
    halves = [forecast_loss(r_hat[s], r[s])[0] for s in (slice(0, 1), slice(1, 3))]
    torch.testing.assert_close(loss, (halves[0] * 1 + halves[1] * 2) / 3)
    (g_w,) = torch.autograd.grad(loss, r_hat)
    assert torch.isfinite(g_w).all()


class _TinyTeacher(nn.Module):
    """A stand-in pretrained encoder: 16x16 image -> (B, 12, 4, 4) feature map."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 12, 4, stride=4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.conv(x) * 3.0)


def _teacher_file(tmp_path):
    torch.manual_seed(0)
    teacher = _TinyTeacher()
    path = tmp_path / "teacher.pt"
    with pytest.warns(DeprecationWarning):  # TorchScript: deprecated, still what users export
        torch.jit.script(teacher).save(str(path))
    return path, teacher


def test_frozen_encoder_teacher_pca_has_unit_mean_variance(tmp_path):
    path, teacher = _teacher_file(tmp_path)
    cfg = dataclasses.replace(TINY, target=f"frozen-encoder:{path}", target_dim=4, teacher_image_size=16)
    model = build_model(cfg, seed=0)
    fit = frames(40)
    with pytest.raises(UserError, match="prepare"):
        model.target_features(fit)
    model.target.prepare(fit, batch_size=16)  # three chunks of the streamed covariance
    y = model.target_features(fit).reshape(-1, 4).double()  # (n * N, Dt) on the fitting frames
    assert y.shape == (40 * 4, 4)
    assert float(y.var(dim=0, unbiased=False).mean()) == pytest.approx(1.0, abs=1e-4)
    cov = torch.cov(y.T, correction=0)
    assert (cov - torch.diag(cov.diagonal())).abs().max() < 1e-4  # principal axes: decorrelated
    assert 0.0 < float(model.target.explained_variance) <= 1.0
    # the teacher is area-pooled to the student's 2x2 grid
    x = torch.from_numpy(fit[:2]).permute(0, 3, 1, 2).float() / 255
    pooled = nn.functional.adaptive_avg_pool2d(teacher(x), 2).flatten(2).transpose(1, 2)
    torch.testing.assert_close(model.target.pooled(x), pooled)
    # frozen: no parameters of the teacher are saved, trained or EMA-updated; the PCA is saved
    assert not any(k.startswith("target.") and "conv" in k for k in model.state_dict())
    before = model.target_features(fit[:3])
    model.update_target()
    assert torch.equal(model.target_features(fit[:3]), before)
    reloaded = build_model(cfg, seed=1)
    reloaded.load_state_dict(model.state_dict())
    assert torch.equal(reloaded.target_features(fit[:3]), before)
    loss, _ = model(fit[:4], fit[4:8])
    loss.backward()
    assert model.predict_residual(fit[:2]).shape == (2, 4, 4)


def test_frozen_run_teacher_is_the_saved_visual_stream(tmp_path):
    teacher = build_model(TINY, seed=5)
    (tmp_path / "final").mkdir()
    save_file({k: v.contiguous() for k, v in teacher.state_dict().items()}, str(tmp_path / "final/model.safetensors"))
    (tmp_path / "config.json").write_text(json.dumps({"model": dataclasses.asdict(TINY), "steps": 6}))
    student = build_model(dataclasses.replace(TINY, interface="special", target=f"frozen-run:{tmp_path}"), seed=0)
    x = frames(3)
    torch.testing.assert_close(student.target_features(x), teacher.encode(x)["visual"], rtol=0, atol=0)
    before = [p.clone() for p in student.target.parameters()]
    loss, _ = student(x, frames(3, seed=1))
    loss.backward()
    student.update_target()  # no-op for a frozen teacher
    assert all(torch.equal(a, b) for a, b in zip(before, student.target.parameters(), strict=True))
    assert all(p.grad is None for p in student.target.parameters())
    with pytest.raises(UserError, match="config.json"):
        build_model(dataclasses.replace(TINY, target=f"frozen-run:{tmp_path / 'missing'}"))


def test_frozen_encoder_accepts_torch_export_programs(tmp_path):
    torch.manual_seed(0)
    teacher = _TinyTeacher()
    teacher.conv.stride = (8, 8)  # a 32x32 teacher input -> (B, 12, 4, 4)
    program = torch.export.export(teacher, (torch.rand(2, 3, 32, 32),), dynamic_shapes=({0: torch.export.Dim("b")},))
    torch.export.save(program, str(tmp_path / "teacher.pt2"))
    cfg = dataclasses.replace(TINY, target=f"frozen-encoder:{tmp_path / 'teacher.pt2'}", target_dim=3,
                              teacher_image_size=32)
    model = build_model(cfg, seed=0)
    model.prepare(frames(8, size=32))
    x = torch.from_numpy(frames(3, size=32, seed=2)).permute(0, 3, 1, 2).float() / 255
    pooled = nn.functional.adaptive_avg_pool2d(teacher(x), 2).flatten(2).transpose(1, 2)
    torch.testing.assert_close(model.target.pooled(x), pooled)
    # the teacher reads the frames at their own 32x32 resolution, not the student's 16x16 input
    t = model.target
    torch.testing.assert_close(model.target_features(x), (pooled - t.mean) @ t.components / t.scale)
    (tmp_path / "junk.pt").write_text("not a model")
    with pytest.raises(UserError, match="junk"):
        build_model(dataclasses.replace(cfg, target=f"frozen-encoder:{tmp_path / 'junk.pt'}"))


def test_targets_import_on_their_own():
    import subprocess
    import sys

    # targets -> models.images must not pull in models.forecast (which imports the targets)
    subprocess.run([sys.executable, "-c", "import predroute.targets"], check=True)
