"""The controlled ViT of RQ1/RQ2 (Appendix B.1, Table B.1; Appendix C.3), in plain PyTorch.

`VisionTransformer` is the visual stream: patch embedding, pre-norm blocks, final norm, with
learned absolute positions, fixed 2-D sine-cosine ones (MAE's) or 1-D RoPE. `TwoStreamEncoder` adds
an optional second stream of extra query tokens (the special tokens of `predroute.interfaces`; this
module does not know what they are for) that reads the patch keys and values in every block:

- tied streams (RQ1): the special tokens are appended to the patch sequence and share the blocks;
- untied streams (Appendix C.3, primary setting): the special stream has its own blocks and final
  norm; the visual stream is its own ViT (patch queries attend to patches only). In block l the
  special queries read keys/values that the special block's own norm1 and K/V projection compute
  from the visual stream's activations at that depth, so no visual-stream weight is reached except
  through those activations: the credit returned through special-token attention is the visual
  stream's only training signal, and blocking it leaves the stream untrained;
- backward-only attention routing (Appendix C.3): with `attn_route` other than "native", in every
  block the special-token queries read the patch keys and values through an identity-forward copy
  `predroute.routing.route(x_v, attn_route, perm)` of the patch activations; the same permutation
  serves every block of one forward pass. With "native" the plain computation runs, no hook.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from predroute.models.images import resize_images
from predroute.models.rope import FlatRope, apply_flat_rope, apply_rope, rope_angles

Rope = tuple[Tensor, Tensor] | FlatRope | None  # (cos, sin), each (L, head_dim // 2); FlatRope; or None (no RoPE)


def attend(q: Tensor, k: Tensor, v: Tensor, need_weights: bool = False) -> tuple[Tensor, Tensor | None]:
    """Softmax attention. q (B, h, Lq, dh), k/v (B, h, Lk, dh) -> (B, h, Lq, dh), probs (B, h, Lq, Lk).

    Training uses the fused SDPA kernel; the explicit softmax runs only when the maps are asked for.
    """
    if not need_weights:
        return F.scaled_dot_product_attention(q, k, v), None
    probs = torch.softmax((q @ k.transpose(-2, -1)) * q.shape[-1] ** -0.5, dim=-1)
    return probs @ v, probs


class Linear(nn.Linear):
    """nn.Linear whose CPU forward is a plain matmul plus an in-place bias add.

    On the CPU, addmm first copies the broadcast bias into the output and then accumulates the
    product onto it; mm + add_ avoids that pass (about 10% of a training step at the cpu preset,
    measured against nn.Linear on one thread). Other devices use F.linear. Same parameters, same
    state_dict keys, still an nn.Linear (weight-decay and init rules go by type).
    """

    def forward(self, x: Tensor) -> Tensor:
        return linear(x, self.weight, self.bias)

    def rows(self, x: Tensor, start: int) -> Tensor:
        """Output channels start: only, without computing the others (a fused qkv's keys and values)."""
        return F.linear(x, self.weight[start:], self.bias[start:])


def linear(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """F.linear, as `Linear` computes it: on the CPU a plain matmul plus an in-place bias add."""
    if x.device.type != "cpu" or bias is None or torch.is_autocast_enabled("cpu"):
        return F.linear(x, weight, bias)
    return torch.matmul(x, weight.t()).add_(bias)


def rotated_heads(qkv: Tensor, heads: int, rope: Rope) -> tuple[Tensor, Tensor, Tensor]:
    """A fused projection (B, L, 3 * inner) -> q, k, v (B, heads, L, inner // heads), q and k rotated.

    The heads are strided views (see `Attention._heads`). A `FlatRope` (inference) rotates q and k
    together in the projection's own layout; (cos, sin) rotates each per head (`apply_rope`)."""
    b, n, three = qkv.shape
    if isinstance(rope, FlatRope):
        inner = three // 3
        qk = apply_flat_rope(qkv[..., :2 * inner], rope).view(b, n, 2, heads, -1)
        q, k = (part.transpose(1, 2) for part in qk.unbind(2))
        return q, k, qkv[..., 2 * inner:].view(b, n, heads, -1).transpose(1, 2)
    q, k, v = (part.transpose(1, 2) for part in qkv.view(b, n, 3, heads, -1).unbind(2))
    if rope is not None:
        q, k = apply_rope(q, *rope), apply_rope(k, *rope)
    return q, k, v


class Attention(nn.Module):
    """Multi-head self-attention with one fused qkv projection."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = Linear(width, 3 * width)
        self.proj = Linear(width, width)

    def _heads(self, t: Tensor, parts: int) -> tuple[Tensor, ...]:  # (B, L, parts*D) -> parts x (B, h, L, dh)
        """Strided views of t. Unbinding at the parts axis before transposing makes the backward stack
        the parts' gradients straight into t's layout: one copy, where unbinding a permuted view costs a
        stack and then a second, reshaping copy (the same values; the copy took ~1% of a cpu-preset
        training step in the profiler)."""
        b, n, _ = t.shape
        return tuple(part.transpose(1, 2) for part in t.view(b, n, parts, self.heads, -1).unbind(2))

    def qkv_heads(self, h: Tensor, rope: Rope) -> tuple[Tensor, Tensor, Tensor]:  # h (B, L, D)
        return rotated_heads(self.qkv(h), self.heads, rope)

    def kv_heads(self, h: Tensor, rope: Rope) -> tuple[Tensor, Tensor]:  # keys/values only, (B, L, D)
        width = h.shape[-1]
        k, v = self._heads(self.qkv.rows(h, width), 2)
        return (apply_rope(k, *rope) if rope is not None else k), v

    def merge(self, o: Tensor) -> Tensor:  # (B, h, L, dh) -> (B, L, D)
        b, _, n, _ = o.shape
        return self.proj(o.transpose(1, 2).reshape(b, n, -1))


class Block(nn.Module):
    """Pre-norm Transformer block: x + attn(norm1(x)), then x + mlp(norm2(x)) (Appendix F.4)."""

    def __init__(self, width: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        hidden = int(width * mlp_ratio)
        self.norm1 = nn.LayerNorm(width)
        self.attn = Attention(width, heads)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(Linear(width, hidden), nn.GELU(), Linear(hidden, width))

    def attn_in(self, x: Tensor, rope: Rope) -> tuple[Tensor, Tensor, Tensor]:  # x (B, L, D)
        return self.attn.qkv_heads(self.norm1(x), rope)

    def attn_out(self, x: Tensor, o: Tensor) -> Tensor:
        """Residual updates from attention output o: x + proj(o), then x + mlp(norm2(x)).

        Each residual sum is written in place into the branch output it adds to (the fresh projection
        and fc2 outputs, which no backward reads), and without autograd the GELU runs in place too: the
        same values bit for bit (fp32 addition is commutative) in fewer new tensors, which saves
        allocations and cache traffic."""
        x = self.attn.merge(o).add_(x)
        fc1, act, fc2 = self.mlp
        h = fc1(self.norm2(x))
        h = act(h) if torch.is_grad_enabled() else torch.ops.aten.gelu_(h, approximate=act.approximate)
        return fc2(h).add_(x)

    def forward(self, x: Tensor, rope: Rope = None) -> Tensor:  # (B, L, D) -> (B, L, D)
        return self.attn_out(x, attend(*self.attn_in(x, rope))[0])


def seeded_init(factory, seed: int | None):
    """`factory()`, its parameters drawn from `seed` when given (the global RNG is left as it was)."""
    if seed is None:
        return factory()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return factory()


def init_weights(module: nn.Module) -> None:
    """ViT initialization: truncated-normal(0.02) weights, zero biases, unit LayerNorms."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm) and m.weight is not None:  # adaptive norms carry no affine
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def sincos_positions(grid: int, width: int, base: float = 10000.0) -> Tensor:
    """(1, grid^2, width) fixed 2-D sine-cosine positions of a raster of patches (MAE's): the first half
    of the channels encodes the patch's row, the second its column, each as [sin, cos] of width / 4
    frequencies base^(-i / (width / 4))."""
    quarter = width // 4
    freq = base ** -(torch.arange(quarter, dtype=torch.float64) / quarter)
    rows, cols = torch.meshgrid(torch.arange(grid, dtype=torch.float64), torch.arange(grid, dtype=torch.float64),
                                indexing="ij")
    halves = []
    for coord in (rows.reshape(-1), cols.reshape(-1)):
        angle = coord[:, None] * freq[None]
        halves += [angle.sin(), angle.cos()]
    return torch.cat(halves, dim=1).float()[None]


class VisionTransformer(nn.Module):
    """The visual stream E_theta_v: image (B, 3, S, S) in [0, 1] -> final-normed patch tokens (B, N, D)."""

    def __init__(self, image_size: int, patch_size: int, depth: int, width: int, heads: int,
                 positions: str = "learned", mlp_ratio: float = 4.0, rope_base: float = 10000.0):
        super().__init__()
        self.image_size, self.patch_size, self.width, self.heads = image_size, patch_size, width, heads
        self.grid = image_size // patch_size
        self.num_patches = self.grid**2
        self.positions, self.rope_base = positions, rope_base
        # Patchify + Linear is the stride-p convolution without the im2col detour.
        self.patch_embed = Linear(3 * patch_size * patch_size, width)
        if positions not in ("learned", "sincos", "rope"):
            raise ValueError(f"positions: expected learned, sincos or rope, got {positions!r}")
        if positions == "sincos" and width % 4:
            raise ValueError(f"positions=sincos: width {width} must be a multiple of 4 (sin, cos of rows and columns)")
        self.pos_embed = nn.Parameter(torch.zeros(1, self.num_patches, width)) if positions == "learned" else None
        # sincos: fixed, not trained, and rebuilt rather than saved (a checkpoint holds no table)
        self.register_buffer("pos_table", sincos_positions(self.grid, width) if positions == "sincos" else None,
                             persistent=False)
        self.blocks = nn.ModuleList(Block(width, heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(width)
        init_weights(self)
        if self.pos_embed is not None:
            nn.init.trunc_normal_(self.pos_embed, std=0.02)

    def rope(self, positions: Tensor) -> Rope:  # positions (L,) long -> angles, or None for learned positions
        if self.positions != "rope":
            return None
        return rope_angles(positions, self.width // self.heads, self.rope_base)

    def patch_positions(self, device: torch.device) -> Tensor:  # (N,) raster order: patch i at RoPE index i
        return torch.arange(self.num_patches, device=device)

    def embed(self, x: Tensor) -> Tensor:  # (B, 3, H, W) in [0, 1] -> first-block input (B, N, D)
        x = resize_images(x, self.image_size)
        b, p, g = x.shape[0], self.patch_size, self.grid
        # Pixels stay in [0, 1]: any affine rescaling is absorbed by patch_embed. Patch vectors are
        # gathered in (row, column, channel) order: from channels-last pixels, which is what uint8
        # frames become (`as_float_images`), the one copy reads runs of p * 3 floats, not single ones
        # (0.3 ms instead of 0.8 ms for 64 frames at the cpu preset). patch_embed.weight keeps the
        # (channel, row, column) columns of a stride-p convolution's kernel; it is reordered to match.
        patches = x.permute(0, 2, 3, 1).reshape(b, g, p, g, p, 3).permute(0, 1, 3, 2, 4, 5).reshape(b, g * g, -1)
        weight = self.patch_embed.weight.view(self.width, 3, p, p).permute(0, 2, 3, 1).reshape(self.width, -1)
        tokens = linear(patches, weight, self.patch_embed.bias)
        if self.pos_embed is not None:
            tokens.add_(self.pos_embed)
        elif self.pos_table is not None:
            tokens.add_(self.pos_table)
        return tokens

    def forward(self, x: Tensor) -> Tensor:  # (B, 3, H, W) -> (B, N, D)
        h = self.embed(x)
        rope = self.rope(self.patch_positions(h.device))
        for blk in self.blocks:
            h = blk(h, rope)
        return self.norm(h)


class TwoStreamEncoder(nn.Module):
    """Visual stream plus an optional stream of extra query tokens (tied or untied, Appendix C.3)."""

    def __init__(self, visual: VisionTransformer, untied: bool = False, isolate_special: bool = False,
                 attn_route: str = "native", mlp_ratio: float = 4.0):
        super().__init__()
        self.visual = visual
        self.untied = untied
        # Untied: the visual stream is its own ViT, so patch queries never read special tokens.
        self.isolate_special = isolate_special or untied
        self.attn_route = attn_route
        self.special_blocks = None
        self.special_norm = None
        if untied:
            depth = len(visual.blocks)
            self.special_blocks = nn.ModuleList(Block(visual.width, visual.heads, mlp_ratio) for _ in range(depth))
            self.special_norm = nn.LayerNorm(visual.width)
            init_weights(self.special_blocks)

    def forward(self, acts: Tensor, special: Tensor | None = None, special_pos: Tensor | None = None,
                perm: Tensor | None = None, need_weights: bool = False, final_norm: bool = True) -> dict:
        """acts (B, N, D) first-block input; special (B, M, D) extra tokens at RoPE indices special_pos (M,).

        Returns dict(visual=(B, N, D), special=(B, M, D) or None, attn=list of (B, h, L, L) or None);
        `final_norm=False` returns the residual streams before the final norms (Appendix F.4).
        """
        vit = self.visual
        rope_v = vit.rope(vit.patch_positions(acts.device))
        if special is None:
            out = self._single(acts, rope_v, need_weights)
            return dict(visual=vit.norm(out[0]) if final_norm else out[0], special=None, attn=out[1])
        rope_s = vit.rope(special_pos) if rope_v is not None else None
        plain = not self.untied and not self.isolate_special and self.attn_route == "native"
        if plain and not need_weights:
            (xv, xs), attn = self._joint(acts, special, rope_v, rope_s), None
        else:
            xv, xs, attn = self._split(acts, special, rope_v, rope_s, perm, need_weights)
        norm_s = self.special_norm if self.untied else vit.norm
        if final_norm:
            xv, xs = vit.norm(xv), norm_s(xs)
        return dict(visual=xv, special=xs, attn=attn)

    def _single(self, x: Tensor, rope: Rope, need_weights: bool) -> tuple[Tensor, list | None]:
        maps = [] if need_weights else None
        for blk in self.visual.blocks:
            o, probs = attend(*blk.attn_in(x, rope), need_weights=need_weights)
            x = blk.attn_out(x, o)
            if need_weights:
                maps.append(probs)
        return x, maps

    def _joint(self, xv: Tensor, xs: Tensor, rope_v: Rope, rope_s: Rope) -> tuple[Tensor, Tensor]:
        """Tied streams, full attention, no hook: one sequence [V; S] through the shared blocks."""
        n = xv.shape[1]
        rope = None if rope_v is None else tuple(torch.cat(p, dim=0) for p in zip(rope_v, rope_s, strict=True))
        x = torch.cat((xv, xs), dim=1)
        for blk in self.visual.blocks:
            x = blk(x, rope)
        return x[:, :n], x[:, n:]

    def _split(self, xv: Tensor, xs: Tensor, rope_v: Rope, rope_s: Rope, perm: Tensor | None,
               need_weights: bool) -> tuple[Tensor, Tensor, list | None]:
        """Patch and special queries attend separately, so special queries can read routed patch K/V."""
        route = None
        if self.attn_route != "native":
            from predroute.routing import route  # lazily: the plain model never imports the operators
        maps = [] if need_weights else None
        for i, bv in enumerate(self.visual.blocks):
            bs = self.special_blocks[i] if self.untied else bv
            qv, kv, vv = bv.attn_in(xv, rope_v)
            qs, ks, vs = bs.attn_in(xs, rope_s)
            # Patch keys/values as the special queries read them (Appendix C.3).
            xr = route(xv, self.attn_route, perm) if route is not None else xv
            if self.untied:
                kr, vr = bs.attn.kv_heads(bs.norm1(xr), rope_v)
            elif route is not None:
                # The full qkv projection of the copy gives K/V bitwise equal to the native ones.
                _, kr, vr = bs.attn_in(xr, rope_v)
            else:
                kr, vr = kv, vv
            if self.isolate_special:
                ov, pv = attend(qv, kv, vv, need_weights)
            else:
                ov, pv = attend(qv, torch.cat((kv, ks), 2), torch.cat((vv, vs), 2), need_weights)
            os_, ps = attend(qs, torch.cat((kr, ks), 2), torch.cat((vr, vs), 2), need_weights)
            xv, xs = bv.attn_out(xv, ov), bs.attn_out(xs, os_)
            if need_weights:
                maps.append(_full_map(pv, ps, xv.shape[1]))
        return xv, xs, maps


def _full_map(pv: Tensor, ps: Tensor, n: int) -> Tensor:
    """Assemble (B, h, L, L) from patch rows (over N or N+M keys) and special rows (over N+M keys)."""
    if pv.shape[-1] == n:  # isolated patch queries: zero attention to the special tokens
        pv = torch.cat((pv, pv.new_zeros(*pv.shape[:-1], ps.shape[-1] - n)), dim=-1)
    return torch.cat((pv, ps), dim=2)
