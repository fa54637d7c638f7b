"""int8 inference of a trained policy: the transformers' matrix products in 8-bit integers (issue 14).

`quantized(model)` returns a copy of a `VLAPolicy` whose vision-tower, prefix and action-expert blocks
compute every projection (qkv, output, both MLP layers) as `Int8Linear`:

- weights: symmetric 7-bit integers (in int8) with one scale per output channel, fixed once from the fp32
  weights (7 bits keep the integer products exact on CPUs without VNNI; `WEIGHT_MAX`);
- activations: symmetric int8 with one scale per row (per token), computed from the row itself at
  every call ("dynamic" quantization);
- the product accumulates exactly in int32 (`torch._int_mm`), then is rescaled to fp32, bias added.

Why per row and not per tensor, as torch's own dynamic quantization (`quantize_dynamic`, fbgemm) does,
although fbgemm's fused kernel is faster: with one scale for the whole batch an episode's actions would
depend on which other episodes share its batch, so batched and one-episode rollouts, and a resumed
evaluation, would differ. Per row, each token's output depends on that token alone, and an integer
accumulation has no summation order: batch composition cannot change a result, bit for bit.

Everything else stays fp32: attention (softmax over fp32 scores), norms, the patch embedding, the
small state / action / time projections, the adaptive-norm modulation (one row per Euler step) and
the Euler sum. The copy is inference-only (no gradients reach int8 weights) and runs on the CPU.
How close its actions and closed-loop outcomes are to fp32, and how much faster it is, are measured
in `benchmarks/policy_precision.py` and `docs/results/eval_speed/`: not bit for bit, so it is an opt-in of the
evaluation (`--precision int8`), recorded in the evaluation's identity like bf16.
"""

from __future__ import annotations

import copy
import warnings

import torch
import torch.nn as nn
from torch import Tensor

from predroute.errors import UserError
from predroute.policies.config import int8_unsupported

# Symmetric ranges, so -x quantizes to -q(x). Weights keep 7 bits: CPUs without VNNI (AVX2, AVX-512F)
# multiply int8 pairs with vpmaddubsw, whose int16 pair sums saturate unless one operand stays within
# [-63, 63]; oneDNN's _int_mm then returns wrong products (measured with ONEDNN_MAX_CPU_ISA=AVX2: off by
# up to 9e5 at 8-bit weights, exact at 7-bit). With 7-bit weights the products are exact everywhere.
ACT_MAX, WEIGHT_MAX = 127, 63


def quantize_rows(x: Tensor, qmax: int = ACT_MAX) -> tuple[Tensor, Tensor]:
    """(R, K) float -> (R, K) int8 in [-qmax, qmax] and (R, 1) float scales, x ~ q * scale, one scale per row."""
    scale = torch.linalg.vector_norm(x, float("inf"), dim=1, keepdim=True).div_(qmax)
    q = torch.div(x, scale.clamp_min(torch.finfo(x.dtype).tiny)).round_()
    return q.to(torch.int8), scale


def int8_linear_eager(x: Tensor, qweight: Tensor, scale: Tensor, bias: Tensor) -> Tensor:
    """(R, K) fp32 @ int8 (K, N) with per-column `scale`, + bias: per-row int8 activations, int32 products."""
    q, row_scale = quantize_rows(x)
    return torch._int_mm(q, qweight).mul(row_scale).mul_(scale).add_(bias)


_compiled = None


def int8_linear(x: Tensor, qweight: Tensor, scale: Tensor, bias: Tensor) -> Tensor:
    """`int8_linear_eager` compiled once per process (inductor, dynamic shapes; a few seconds).

    Eager, the quantization's elementwise passes cost more than the integer product saves (slower than
    fp32 at the cpu preset); fused, the projections run several times faster than fp32 where the CPU
    has int8 dot-product units (VNNI), which makes the policy about 1.4x faster at the evaluator's
    batch (`benchmarks/policy_precision.py`, `docs/results/eval_speed/`). The fused kernels compute the
    same operations in the same order, and `tests/test_quantize.py` checks they give the eager result
    bit for bit. Where the compiler cannot
    run (no C++ toolchain), a warning says so once and the eager path is used."""
    global _compiled
    if _compiled is not int8_linear_eager:
        try:
            with warnings.catch_warnings():  # torch.compile's own imports warn of torch.jit's deprecation
                warnings.filterwarnings("ignore", ".*torch.jit.script_method. is deprecated", DeprecationWarning)
                _compiled = _compiled or torch.compile(int8_linear_eager, dynamic=True)
                return _compiled(x, qweight, scale, bias)
        except Exception as err:  # noqa: BLE001 (inductor's failures have no common type)
            warnings.warn(f"precision int8: torch.compile failed ({type(err).__name__}: {str(err)[:200]}); "
                          "running the int8 projections eagerly (same results, slower than fp32)", stacklevel=2)
            _compiled = int8_linear_eager
    return int8_linear_eager(x, qweight, scale, bias)


class Int8Linear(nn.Module):
    """A `Linear`'s inference forward in int8 (module docstring); `rows(x, start)` as `Linear.rows`."""

    def __init__(self, linear: nn.Linear):
        super().__init__()
        w = linear.weight.detach().float()
        q, scale = quantize_rows(w, WEIGHT_MAX)  # per output channel
        self.in_features, self.out_features = linear.in_features, linear.out_features
        self.register_buffer("qweight", q.t().contiguous())  # (K, N), the layout _int_mm reads
        self.register_buffer("scale", scale.reshape(-1))  # (N,)
        bias = torch.zeros(self.out_features) if linear.bias is None else linear.bias.detach().float().clone()
        self.register_buffer("bias", bias)
        self._rows: dict[int, tuple[Tensor, Tensor, Tensor]] = {}  # start -> that slice, contiguous

    def forward(self, x: Tensor) -> Tensor:  # (..., K) -> (..., N)
        return self._project(x, self.qweight, self.scale, self.bias)

    def rows(self, x: Tensor, start: int) -> Tensor:
        """Output channels start: only (the keys and values of a fused qkv projection)."""
        if start not in self._rows:
            self._rows[start] = (self.qweight[:, start:].contiguous(), self.scale[start:], self.bias[start:])
        return self._project(x, *self._rows[start])

    @staticmethod
    def _project(x: Tensor, qweight: Tensor, scale: Tensor, bias: Tensor) -> Tensor:
        lead, k = x.shape[:-1], x.shape[-1]
        return int8_linear(x.reshape(-1, k).float(), qweight, scale, bias).reshape(*lead, qweight.shape[1])

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, int8"


def _block_linears(block: nn.Module) -> list[tuple[nn.Module, str]]:
    """(parent, attribute) of a block's four projections: qkv, output, MLP in and out."""
    attn = getattr(block, "attn", block)  # vit.Block keeps them in .attn; ExpertBlock on itself
    return [(attn, "qkv"), (attn, "proj"), (block.mlp, "0"), (block.mlp, "2")]


def quantized(model: nn.Module) -> nn.Module:
    """An inference copy of a VLAPolicy with its blocks' projections in int8 (module docstring); the
    model itself is left as it is."""
    if why := int8_unsupported(next(model.parameters()).device.type):
        raise UserError(why)
    out = copy.deepcopy(model).eval()
    blocks = [*(out.vision.blocks if out.vision is not None else ()), *out.blocks, *out.expert]
    for block in blocks:
        for parent, name in _block_linears(block):
            setattr(parent, name, Int8Linear(getattr(parent, name)))
    out.requires_grad_(False)
    return out
