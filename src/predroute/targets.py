"""Forecast targets: target encoders, residual targets and region pooling (Section 3.1, B.1, B.4).

Every target encoder maps a float image batch (B, 3, H, W) in [0, 1] to target features
Y = (B, N, Dt) on the student's N-token grid, under no_grad, and has `update(online)` (one EMA step;
a no-op for frozen teachers) and `prepare(frames)` (what a frozen teacher must fit; a no-op otherwise).

- `EMATarget`: the momentum encoder E_theta_bar of eq. (1), m = 0.996, updated after every optimizer
  step with theta_bar <- m theta_bar + (1 - m) theta (I-JEPA's explicit form
  `p_k.mul_(m).add_((1 - m) * p_q.detach())`, batched over all tensors with torch._foreach ops).
  It copies the visual stream only: the target definition is the same function of the image for
  every interface (the paper matches target definition and horizon across interfaces, B.1).
- `FrozenRunTarget` ("frozen-run:DIR"): the visual stream of a saved predroute run, read from
  `DIR/config.json` and `DIR/final/model.safetensors` (the forecast-trained teacher of B.4).
- `FrozenEncoderTarget` ("frozen-encoder:PATH"): a local TorchScript encoder (e.g. an exported
  SigLIP-B/16), its final grid area-pooled to the student grid, then a fixed PCA projection fitted on
  training frames and normalized to unit mean variance (B.4). Nothing is downloaded.
"""

from __future__ import annotations

import copy
import math
import warnings
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor
from tqdm import tqdm

from predroute.errors import UserError
from predroute.models.config import load_visual_stream, read_run_model_config  # noqa: F401
from predroute.models.images import as_float_images, resize_images


def residual_target(y_t: Tensor, y_th: Tensor) -> Tensor:
    """r_i = sg(y_{t+h,i} - y_{t,i}), eq. (1). (B, N, Dt) each -> (B, N, Dt), no graph."""
    return (y_th - y_t).detach()


@torch.no_grad()
def ema_update_(target: list[Tensor], online: list[Tensor], momentum: float) -> None:
    """theta_bar <- m theta_bar + (1 - m) theta, in place, all tensors at once.

    Rounds exactly like `p_k.mul_(m).add_((1 - m) * p_q.detach())` per tensor: the product
    (1 - m) * p_q is formed first, then added (no fused multiply-add with a different rounding).
    """
    scaled = torch._foreach_mul([p.detach() for p in online], 1.0 - momentum)
    torch._foreach_mul_(target, momentum)
    torch._foreach_add_(target, scaled)


def area_pool_tokens(features: Tensor, grid: int) -> Tensor:
    """Area-pool an encoder's final grid to grid x grid tokens: (B, C, h, w) or (B, T, C) -> (B, grid^2, C).

    Token inputs must be a square grid, optionally after one leading class token (T = s^2 + 1).
    """
    if features.dim() == 3:
        b, t, c = features.shape
        side = math.isqrt(t)
        if side * side != t and math.isqrt(t - 1) ** 2 == t - 1:
            features, side = features[:, 1:], math.isqrt(t - 1)  # drop a class token
        elif side * side != t:
            raise UserError(f"frozen teacher: {t} output tokens do not form a square grid")
        features = features.transpose(1, 2).reshape(b, c, side, side)
    if features.dim() != 4:
        raise UserError(f"frozen teacher: expected (B, C, h, w) or (B, T, C) features, got {tuple(features.shape)}")
    if features.shape[-2:] != (grid, grid):
        features = F.adaptive_avg_pool2d(features, grid)
    return features.flatten(2).transpose(1, 2)


def region_index(grid: int, regions: int) -> Tensor:
    """(N,) long: the region (row-major on a sqrt(regions)^2 region grid) of each row-major patch."""
    side = math.isqrt(regions)
    if side * side != regions or grid % side:
        raise ValueError(f"{regions} regions do not tile a {grid}x{grid} patch grid")
    rows = torch.arange(grid) // (grid // side)
    return (rows[:, None] * side + rows[None, :]).reshape(-1)


def region_pool(tokens: Tensor, regions: int) -> Tensor:
    """Mean over the patches of each region: (B, N, D) -> (B, regions, D), e.g. the VLA's 4x4 targets."""
    b, n, d = tokens.shape
    grid, side = math.isqrt(n), math.isqrt(regions)
    s = grid // (side or 1)
    if grid * grid != n:
        raise ValueError(f"{n} tokens do not form a square grid")
    region_index(grid, regions)  # validates the tiling
    return tokens.reshape(b, side, s, side, s, d).mean(dim=(2, 4)).reshape(b, regions, d)


class EMATarget(nn.Module):
    """Momentum copy of the online visual stream (eq. 1; m = 0.996 in Table B.1)."""

    def __init__(self, online: nn.Module, momentum: float = 0.996):
        super().__init__()
        self.encoder = copy.deepcopy(online).requires_grad_(False)
        self.momentum = momentum
        self.image_size, self.dim = online.image_size, online.width

    def forward(self, x: Tensor) -> Tensor:  # (B, 3, H, W) -> (B, N, D)
        with torch.no_grad():
            return self.encoder(x)

    def update(self, online: nn.Module) -> None:
        ema_update_(list(self.encoder.parameters()), list(online.parameters()), self.momentum)

    def prepare(self, frames) -> None:  # nothing to fit
        return None


class FrozenRunTarget(nn.Module):
    """The frozen visual stream of a saved predroute run directory (Appendix B.4, first teacher)."""

    def __init__(self, run_dir: str | Path, grid: int):
        super().__init__()
        self.encoder = load_visual_stream(run_dir).requires_grad_(False).eval()
        self.grid = grid
        self.image_size, self.dim = self.encoder.image_size, self.encoder.width

    def train(self, mode: bool = True):  # a frozen teacher stays in eval mode
        return super().train(False)

    def forward(self, x: Tensor) -> Tensor:  # (B, 3, H, W) -> (B, N, D_teacher)
        with torch.no_grad():
            y = self.encoder(x)
            return y if self.encoder.grid == self.grid else area_pool_tokens(
                y.transpose(1, 2).reshape(y.shape[0], -1, self.encoder.grid, self.encoder.grid), self.grid)

    def update(self, online: nn.Module) -> None:
        return None

    def prepare(self, frames) -> None:
        return None


class FrozenEncoderTarget(nn.Module):
    """Local TorchScript encoder + area pooling + PCA to unit mean variance (Appendix B.4, SigLIP teacher).

    The file is TorchScript (`torch.jit.save`) or, with suffix `.pt2`, a `torch.export` program
    (TorchScript is deprecated in recent PyTorch). The module takes float (B, 3, S, S) in [0, 1] at S = `image_size` (it owns any further
    normalization) and returns (B, C, h, w) or (B, T, C) final features. It is not a submodule: its
    weights are not saved with the student; the fitted PCA (buffers) is.
    """

    def __init__(self, path: str | Path, grid: int, dim: int, image_size: int = 224):
        super().__init__()
        teacher = load_teacher(path)
        object.__setattr__(self, "_teacher", teacher)  # kept out of state_dict and parameters()
        object.__setattr__(self, "_teacher_device", torch.device("cpu"))
        self.grid, self.dim, self.image_size = grid, dim, image_size
        self.register_buffer("mean", torch.zeros(0))
        self.register_buffer("components", torch.zeros(0, dim))  # (C, Dt)
        self.register_buffer("scale", torch.ones(()))
        self.register_buffer("explained_variance", torch.zeros(()))  # fraction of variance kept by the PCA

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in ("mean", "components"):  # shapes are known only once fitted
            if prefix + name in state_dict:
                setattr(self, name, torch.empty_like(state_dict[prefix + name], device=self.scale.device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def fitted(self) -> bool:
        return self.mean.numel() > 0

    def pooled(self, x: Tensor) -> Tensor:  # (B, 3, H, W) -> teacher features on the grid (B, N, C)
        if self._teacher_device != x.device:
            self._teacher.to(x.device)
            object.__setattr__(self, "_teacher_device", x.device)
        with torch.no_grad():
            out = self._teacher(resize_images(x, self.image_size))
            out = out[0] if isinstance(out, (tuple, list)) else out
            return area_pool_tokens(out.float(), self.grid)

    def forward(self, x: Tensor) -> Tensor:  # (B, 3, H, W) -> (B, N, Dt)
        if not self.fitted:
            raise UserError("frozen-encoder target: call model.prepare(frames) on training frames first (PCA fit)")
        with torch.no_grad():
            return (self.pooled(x) - self.mean) @ self.components / self.scale

    @torch.no_grad()
    def prepare(self, frames, batch_size: int = 64) -> None:
        """Fit the PCA on training frames uint8 (n, H, W, 3): top-Dt components, unit mean variance.

        The covariance of the pooled token features is accumulated in float64 chunk by chunk, so
        8,192 frames x 64 tokens x 768 channels never sit in memory at once.
        """
        total, outer, count = None, None, 0
        for i in tqdm(range(0, len(frames), batch_size), desc="teacher PCA", disable=None):
            f = self.pooled(as_float_images(frames[i:i + batch_size], self.scale.device))
            f = f.reshape(-1, f.shape[-1]).double()
            total = f.sum(0) if total is None else total + f.sum(0)
            outer = f.T @ f if outer is None else outer + f.T @ f
            count += f.shape[0]
        if total is None:
            raise UserError("frozen-encoder: prepare(frames) got no frames to fit the PCA on")
        if total.shape[0] < self.dim:
            raise UserError(f"frozen-encoder: teacher has {total.shape[0]} channels, fewer than target_dim={self.dim}")
        mean = total / count
        cov = outer / count - torch.outer(mean, mean)
        self._set_projection(mean, cov)

    def _set_projection(self, mean: Tensor, cov: Tensor) -> None:  # (C,), (C, C) float64
        evals, evecs = torch.linalg.eigh(cov)  # ascending
        evals, evecs = evals.flip(0)[: self.dim].clamp_min(0), evecs.flip(1)[:, : self.dim]
        # Fix each component's sign (largest entry positive) so refits give the same projection.
        evecs = evecs * evecs.gather(0, evecs.abs().argmax(0, keepdim=True)).sign()
        self.mean = mean.float()
        self.components = evecs.float()
        # Projected variances are the eigenvalues: divide by sqrt(their mean) for unit mean variance.
        self.scale = evals.mean().sqrt().float().clamp_min(1e-12)
        self.explained_variance = (evals.sum() / cov.diagonal().sum().clamp_min(1e-30)).float()

    def update(self, online: nn.Module) -> None:
        return None


def load_teacher(path: str | Path) -> nn.Module:
    """A local pretrained encoder: TorchScript file, or a `torch.export` program (`.pt2`). No downloads."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"frozen-encoder: {path} is not a file (expected a TorchScript or .pt2 encoder)")
    try:
        if path.suffix == ".pt2":
            return torch.export.load(str(path)).module()
        with warnings.catch_warnings():  # TorchScript is deprecated, but it is the format users have
            warnings.simplefilter("ignore", DeprecationWarning)
            return torch.jit.load(str(path), map_location="cpu").eval()
    except (RuntimeError, ValueError) as err:
        raise UserError(f"frozen-encoder: cannot load {path} as TorchScript / torch.export ({err})") from None


def build_target(spec: str, online: nn.Module, grid: int, momentum: float = 0.996, target_dim: int = 0,
                 teacher_image_size: int = 224) -> nn.Module:
    """"ema" | "frozen-run:DIR" | "frozen-encoder:PATH" -> a target encoder (see module docstring)."""
    if spec == "ema":
        return EMATarget(online, momentum)
    kind, _, where = spec.partition(":")
    if kind == "frozen-run" and where:
        return FrozenRunTarget(where, grid)
    if kind == "frozen-encoder" and where:
        return FrozenEncoderTarget(where, grid, target_dim or online.width, teacher_image_size)
    raise UserError(f"target: unknown {spec!r}; expected 'ema', 'frozen-run:DIR' or 'frozen-encoder:PATH'")
