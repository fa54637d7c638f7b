"""Image batches as every model entry point accepts them (common.md, "Images").

A batch is uint8 `(B, H, W, 3)` (numpy or tensor, upright frames as the data layer stores them) or
float `(B, 3, H, W)` in [0, 1]. Models convert and area-resize to their own `image_size` here, so
the controlled ViT, the frozen teachers and the VLA agree on one conversion.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from predroute.errors import UserError


def as_float_images(images: np.ndarray | Tensor, device: torch.device | None = None) -> Tensor:
    """uint8 (B, H, W, 3) or float (B, 3, H, W) -> float32 (B, 3, H, W) in [0, 1] on `device`."""
    if isinstance(images, np.ndarray):
        images = torch.from_numpy(np.ascontiguousarray(images))
    if not isinstance(images, Tensor):
        raise UserError(f"images: expected a numpy array or torch tensor, got {type(images).__name__}")
    if images.dim() != 4:
        raise UserError(f"images: expected a batch of 4 dims, uint8 (B,H,W,3) or float (B,3,H,W), got shape {tuple(images.shape)}")
    if images.dtype == torch.uint8:
        if images.shape[-1] != 3:
            raise UserError(f"images: uint8 batch must be (B, H, W, 3), got shape {tuple(images.shape)}")
        # Move the compact uint8 first, convert on the device.
        return images.to(device).permute(0, 3, 1, 2).float().div_(255.0)
    if images.is_floating_point():
        if images.shape[1] != 3:
            raise UserError(f"images: float batch must be (B, 3, H, W) in [0, 1], got shape {tuple(images.shape)}")
        return images.to(device=device, dtype=torch.float32)
    raise UserError(f"images: expected uint8 or float dtype, got {images.dtype}")


def resize_images(x: Tensor, size: int) -> Tensor:  # (B, 3, H, W) -> (B, 3, size, size)
    """Area resize (averaging whole source pixels when shrinking); bilinear when enlarging."""
    if x.shape[-2:] == (size, size):
        return x
    if x.shape[-2] >= size and x.shape[-1] >= size:
        return F.interpolate(x, size=(size, size), mode="area")
    return F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)


def to_model_input(images: np.ndarray | Tensor, size: int, device: torch.device | None = None) -> Tensor:
    """Any accepted batch -> float32 (B, 3, size, size) in [0, 1]."""
    return resize_images(as_float_images(images, device), size)
