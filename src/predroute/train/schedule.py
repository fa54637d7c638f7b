"""The optimisation of Table B.1: AdamW (lr 1e-3, weight decay 0.05), 200 warm-up steps, cosine decay.

Weight decay applies to the weight matrices of Linear and Conv layers only. Biases, LayerNorm gains
and shifts, learned absolute position embeddings, special tokens and position queries are not
decayed: a norm gain decayed toward 0 (rather than toward its identity value 1) and a bias have
nothing to regularise, and position embeddings / learned tokens are per-position inputs whose
shrinkage would erase exactly the position code the interfaces compare (ViT, DeiT, MAE and I-JEPA
exclude the same set). The rule goes by module type, not by parameter name, so it holds for any
model built from nn.Linear / nn.Conv* layers and raw nn.Parameter embeddings.
"""

from __future__ import annotations

import math
from functools import partial

import torch
from torch import nn

DECAYED_MODULES = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d)


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: Linear/Conv weights decayed, every other trainable parameter not."""
    decayed = {
        id(m.weight) for m in model.modules() if isinstance(m, DECAYED_MODULES) and m.weight is not None
    }
    trainable = [p for p in model.parameters() if p.requires_grad]  # the EMA target is not trained
    decay = [p for p in trainable if id(p) in decayed]
    keep = [p for p in trainable if id(p) not in decayed]
    return [
        {"params": decay, "weight_decay": weight_decay},
        {"params": keep, "weight_decay": 0.0},
    ]


FUSED_DEVICES = ("cpu", "cuda")  # where torch.optim.AdamW has its fused (one-kernel) implementation


def build_optimizer(model: nn.Module, cfg) -> torch.optim.AdamW:
    """AdamW over the trainable parameters of `model` with the groups of `param_groups`.

    Fused where PyTorch has the kernel (all parameters on the CPU or all on CUDA): the update rule of
    the per-tensor loop (equal to it up to fp32 rounding) in one pass over all tensors; at the cpu
    preset on one thread the step takes 0.7 ms instead of 2.6 ms. A checkpoint keeps the flag with
    the optimizer state, so a resumed run steps exactly as it did before.
    """
    groups = param_groups(model, cfg.weight_decay)
    devices = {p.device.type for g in groups for p in g["params"]}
    fused = len(devices) == 1 and devices <= set(FUSED_DEVICES)
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay,
                             fused=fused or None)


def lr_factor(step: int, warmup: int, steps: int) -> float:
    """Multiplier of the peak lr for optimizer step `step` (0-based; LambdaLR's epoch counter).

    Linear warm-up (step + 1) / warmup, so the first step already moves and step warmup - 1 runs at
    the peak; then cosine decay 0.5 (1 + cos(pi (step - warmup) / (steps - warmup))), which is 1 at
    step = warmup and 0 at step = steps (one past the last optimizer step).
    """
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, steps - warmup))
    return 0.5 * (1.0 + math.cos(math.pi * progress))


def build_scheduler(optimizer: torch.optim.Optimizer, cfg) -> torch.optim.lr_scheduler.LambdaLR:
    """LambdaLR with `lr_factor`; a functools.partial so that its state_dict pickles."""
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, partial(lr_factor, warmup=cfg.warmup, steps=cfg.steps)
    )
