"""A compact pi0.5-style VLA with every prediction interface of RQ3 (Section 6, Appendix D.1, F.3).

The model follows openpi's split (`embed_prefix`, `embed_suffix`, `compute_loss`, `sample_actions`):

    prefix  = [main image tokens (N), wrist image tokens (N), language tokens (L, padded), state token]
    special = M prediction tokens (the special-token interfaces only)
    suffix  = H noisy action tokens (the action expert, flow matching)

- Vision tower: the project's ViT (`models.vit.VisionTransformer`, learned absolute positions as in
  SigLIP, or with `vision_positions="sincos"` fixed 2-D sine-cosine ones), one set of weights for
  both cameras, each output projected to the prefix width.
- Prefix transformer (the "VLM"): bidirectional attention over the valid prefix tokens, 1-D RoPE at
  positions `cumsum(valid) - 1`, so padding and a masked camera do not advance the index (openpi's
  `embed_prefix` / `make_att_2d_masks` convention).
- Attention pattern, built by construction rather than by one big mask: in every layer the prefix
  queries read the prefix keys/values only; the special queries read the prefix and the special
  keys/values; the action queries read the prefix and the action keys/values. So the special tokens
  are isolated (no other token reads them) and the prefix never reads the suffix, at training and at
  inference, and the prefix keys/values of one observation are computed once and reused for every
  integration step of `sample_actions`.
- Action expert: its own weights and the prefix's depth, joint attention layer by layer; flow matching
  on chunks of H actions (pi0: x_t = t eps + (1 - t) a, target u = eps - a, t ~ Beta(1.5, 1)), Euler
  integration from t = 1 to 0 in `num_steps` steps at inference. Time conditioning is one switch:
  "adanorm" (pi0.5: the expert's LayerNorms are scaled and shifted by an MLP of the time embedding) or
  "concat" (pi0: the time embedding is concatenated with each action token's embedding).
  `action_loss="regression"` (not pi0's; an ablation of the objective) trains the same expert as a
  regression head instead: its H action tokens start from zeros at time 1 and it outputs the chunk itself
  (MSE), one pass at inference, no noise (`benchmarks/policy_privileged.py` measured the two objectives
  on one MLP at the `cpu` preset's budget).
- State: one token, a linear projection of the normalized proprioceptive state. pi0.5 writes the
  state as discretized text tokens of its pretrained vocabulary; a model trained from scratch on CPU
  has no such vocabulary to reuse, and a projection keeps sub-millimetre precision that 256 bins over
  the workspace (about 2 mm) would lose, where grasp success turns on millimetres. With
  `state_history` k > 0 (off by default, and not in pi0.5) the token also reads the state's change over
  the last k steps, a one-number memory of the motion (`normalize.with_history`). Where the token sits is
  one switch, `state_site`: "prefix" (pi0.5's place, the last prefix token, read by every prefix and
  suffix token) or "expert" (pi0's: the action expert's first token, at expert width, reading the prefix
  and itself; the action tokens read it directly, and nothing in the prefix does). `privileged=True`
  (oracle perception, an instrument, not a policy) widens the token's input with every body's centre
  relative to the gripper (`normalize.body_features`), the privileged MLP's inputs: what this VLA
  reaches once perception is solved.
- `blind=True` (an ablation, interface `none` only): no camera enters the prefix and there is no vision
  tower; the policy reads the instruction and the state, as the blind MLP of
  `benchmarks/policy_privileged.py` reads a task one-hot and the state. Two more ablations of the cameras
  (interface `none`): `blank_cameras` feeds mid-grey frames at training and inference, so the camera
  tokens are there and carry nothing; `camera_dropout` p masks out both cameras' tokens (as keys, and in
  the rotary count) for a share p of the training samples, so the policy also learns to act without them;
  `sample_actions(cameras=...)` masks them the same way at inference (any policy, evaluated without its
  images: `load_policy(cameras=False)`).

Prediction interfaces (`INTERFACES`), all through `predroute.interfaces`, `targets` and `objective`:
`none` (no forecast parameters), `special16` (16 tokens, 4x4 region-pooled targets), `special_full`
(M = N, native cumulative indices after the language and state tokens), `anchored_full` (M = N, token k at
index D + k with D the valid visual positions, so its offset to main patch k is D for every prompt),
`vision` (read at the main-camera tokens of the prefix output) and `vision_shuffled` (the vision route,
future targets permuted across the batch). Target: an EMA copy of the vision tower (m = 0.996), residual
z(o_{t+h}) - z(o_t) of the main camera, the motion-weighted l2 of `predroute.objective`, weight lambda.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from predroute.errors import UserError
from predroute.interfaces import PredictionInterface, special_positions
from predroute.models.images import to_model_input
from predroute.models.rope import flat_rope, rope_angles
from predroute.models.vit import Block, Linear, VisionTransformer, init_weights, rotated_heads, seeded_init
from predroute.objective import forecast_loss
from predroute.policies.config import INTERFACES, TIME_CONDITIONING, PolicyConfig  # noqa: F401  (re-exported)
from predroute.targets import EMATarget, region_pool, residual_target


def build_policy(cfg: PolicyConfig, seed: int | None = None) -> VLAPolicy:
    """VLAPolicy for cfg; with `seed`, the initialization is drawn from it (global RNG untouched)."""
    return seeded_init(lambda: VLAPolicy(cfg), seed)


def init_vision_tower(model: VLAPolicy, run_dir: str | Path) -> None:
    """Start the policy's vision tower (and its EMA target) from the trained visual stream of a
    forecasting run (`predroute train forecast`, a `study rq1` run): the counterpart of pi0.5 starting
    from a pretrained VLM. The run's ViT must have the tower's shape (side, patch, depth, width, heads,
    positions); anything else is refused, naming what differs."""
    from predroute.models.config import load_visual_stream

    stream = load_visual_stream(run_dir)
    cfg = model.cfg
    want = dict(image_size=cfg.image_size, patch_size=cfg.patch_size, depth=cfg.vision_depth,
                width=cfg.vision_width, heads=cfg.vision_heads, positions=cfg.vision_positions)
    have = dict(image_size=stream.image_size, patch_size=stream.patch_size, depth=len(stream.blocks),
                width=stream.width, heads=stream.heads, positions=stream.positions)
    mine, theirs = model.vision.state_dict(), stream.state_dict()
    shapes = {k: tuple(v.shape) for k, v in theirs.items()} == {k: tuple(v.shape) for k, v in mine.items()}
    if want != have or not shapes:
        raise UserError(f"--init-vision {run_dir}: its visual stream ({have}, {len(theirs)} tensors) does not "
                        f"fit the policy's vision tower ({want}, {len(mine)} tensors)")
    with torch.no_grad():
        model.vision.load_state_dict(theirs)
        if getattr(model, "target", None) is not None:
            model.target.encoder.load_state_dict(theirs)


def time_embedding(t: Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> Tensor:
    """Sine-cosine embedding of flow times t (B,) -> (B, dim), pi0's periods."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, device=t.device, dtype=torch.float64)
    period = min_period * (max_period / min_period) ** fraction
    angle = (2 * math.pi / period)[None] * t.to(torch.float64)[:, None]
    return torch.cat((angle.sin(), angle.cos()), dim=-1).float()


def key_mask(key_valid: Tensor) -> Tensor:
    """(B, Lk) bool -> (B, 1, 1, Lk) float additive mask (0 valid, -inf not): what SDPA makes of a boolean
    mask on every call (the same values bit for bit), made once per forward."""
    mask = torch.zeros(key_valid.shape, device=key_valid.device)
    return mask.masked_fill_(~key_valid, float("-inf"))[:, None, None, :]


def attend_masked(q: Tensor, k: Tensor, v: Tensor, mask: Tensor) -> Tensor:
    """SDPA of q (B, h, Lq, dh) over keys k, v (B, h, Lk, dh) under a `key_mask` (B, 1, 1, Lk)."""
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)


def trim_padding(tokens: Tensor) -> Tensor:
    """(B, L) ids -> (B, L') with the trailing columns that are padding in every row dropped. Padding is
    masked as a key and advances no rotary index, so the valid tokens' outputs are the same (up to the
    summation order of the attention kernel); the prefix is shorter (Section 6, inference only)."""
    used = torch.nonzero(tokens.ne(0).any(dim=0))
    return tokens[:, :int(used.max()) + 1] if len(used) else tokens[:, :0]


class JointKV:
    """Per-layer keys and values [prefix | own] of the tokens that read the prefix (the action expert, the
    special tokens), with their key mask. The prefix part is copied in once; each pass writes its own
    tokens' keys and values into the tail, so the `num_steps` Euler steps of one chunk reuse one buffer
    instead of concatenating the prefix anew in every layer of every step."""

    def __init__(self, kv: list, valid: Tensor, n: int, own: Tensor | None = None):
        """own: optional (n, n) bool, own[i, j] whether own token i reads own token j (default: all do); the
        mask is then (B, 1, n, n_prefix + n) instead of one row shared by every query."""
        b, h, self.n_prefix, dh = kv[0][0].shape
        self.k = [torch.cat((k, k.new_empty(b, h, n, dh)), 2) for k, _ in kv]
        self.v = [torch.cat((v, v.new_empty(b, h, n, dh)), 2) for _, v in kv]
        self.mask = key_mask(torch.cat((valid, valid.new_ones(b, n)), dim=1))
        if own is not None:
            blocked = torch.zeros(n, self.n_prefix + n, device=valid.device)
            blocked[:, self.n_prefix:].masked_fill_(~own.to(valid.device), float("-inf"))
            self.mask = self.mask + blocked

    def attend(self, layer: int, q: Tensor, k: Tensor, v: Tensor, weights: list | None = None) -> Tensor:
        """q (B, h, n, dh) over the prefix and the n own keys k, v (B, h, n, dh) of this layer. With a
        `weights` list the attention is computed explicitly and its probabilities (B, h, n, n_prefix + n)
        are appended to it (an audit's view; the same values as SDPA up to summation order)."""
        keys, values = self.k[layer], self.v[layer]
        keys[:, :, self.n_prefix:] = k
        values[:, :, self.n_prefix:] = v
        if weights is None:
            return attend_masked(q, keys, values, self.mask)
        p = torch.softmax(q @ keys.transpose(-1, -2) / q.shape[-1] ** 0.5 + self.mask, dim=-1)
        weights.append(p)
        return p @ values


class ExpertBlock(nn.Module):
    """Action-expert block: pre-norm attention + MLP of width `width`, attention in the prefix's head space
    (heads x head_dim, so its keys and values concatenate with the prefix's), norms optionally modulated
    by the time condition (adaptive LayerNorm, zero-initialized so it starts as a plain block)."""

    def __init__(self, width: int, heads: int, head_dim: int, mlp_ratio: float, adanorm: bool):
        super().__init__()
        self.heads, inner = heads, heads * head_dim
        self.norm1 = nn.LayerNorm(width, elementwise_affine=not adanorm)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=not adanorm)
        self.qkv = Linear(width, 3 * inner)
        self.proj = Linear(inner, width)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(Linear(width, hidden), nn.GELU(), Linear(hidden, width))
        self.modulation = Linear(width, 4 * width) if adanorm else None

    def _modulate(self, h: Tensor, cond: Tensor | None, part: int) -> Tensor:
        if self.modulation is None:
            return h
        shift, scale = self.modulation(cond).chunk(4, dim=-1)[2 * part:2 * part + 2]
        return h * (1 + scale[:, None]) + shift[:, None]

    def attn_in(self, x: Tensor, rope, cond: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        return rotated_heads(self.qkv(self._modulate(self.norm1(x), cond, 0)), self.heads, rope)

    def attn_out(self, x: Tensor, o: Tensor, cond: Tensor | None) -> Tensor:
        b, _, n, _ = o.shape
        x = x + self.proj(o.transpose(1, 2).reshape(b, n, -1))
        return x + self.mlp(self._modulate(self.norm2(x), cond, 1))


class VLAPolicy(nn.Module):
    """Vision tower + prefix transformer + action expert + one prediction interface (module docstring)."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        self.vision = None if cfg.blind else VisionTransformer(
            cfg.image_size, cfg.patch_size, cfg.vision_depth, cfg.vision_width, cfg.vision_heads,
            cfg.vision_positions, cfg.mlp_ratio)
        w, we, head_dim = cfg.width, cfg.expert_width, cfg.width // cfg.heads
        self.vision_proj = None if cfg.blind else Linear(cfg.vision_width, w)
        self.lang_embed = nn.Embedding(cfg.vocab_size, w)
        self.state_proj = Linear(cfg.state_inputs, w if cfg.state_site == "prefix" else we)
        self.blocks = nn.ModuleList(Block(w, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(w)
        adanorm = cfg.time_conditioning == "adanorm"
        self.expert = nn.ModuleList(ExpertBlock(we, cfg.heads, head_dim, cfg.mlp_ratio, adanorm)
                                    for _ in range(cfg.depth))
        self.expert_norm = nn.LayerNorm(we, elementwise_affine=not adanorm)
        self.action_in = Linear(cfg.action_dim, we)
        self.time_mlp = nn.Sequential(Linear(we if adanorm else 2 * we, we), nn.SiLU(), Linear(we, we))
        self.final_modulation = Linear(we, 2 * we) if adanorm else None
        self.action_out = Linear(we, cfg.action_dim)
        for module in (self.vision_proj, self.state_proj, self.blocks, self.norm, self.expert, self.expert_norm,
                       self.action_in, self.time_mlp, self.action_out):
            if module is not None:
                init_weights(module)
        nn.init.trunc_normal_(self.lang_embed.weight, std=0.02)
        for block in self.expert:  # adaptive norms start as plain norms
            if block.modulation is not None:
                nn.init.zeros_(block.modulation.weight)
                nn.init.zeros_(block.modulation.bias)
        if self.final_modulation is not None:
            nn.init.zeros_(self.final_modulation.weight)
            nn.init.zeros_(self.final_modulation.bias)
        self.target = self.interface = None
        if cfg.forecasts:
            self.target = EMATarget(self.vision, cfg.ema_momentum)
            site = "vision" if cfg.interface.startswith("vision") else "special"
            n_targets = cfg.n_special or cfg.num_patches
            self.interface = PredictionInterface(site, n_targets, w, cfg.vision_width, head_hidden=cfg.head_hidden)
        self.register_buffer("_device", torch.zeros(()), persistent=False)

    # ------------------------------------------------------------------ prefix
    def embed_prefix(self, images: Tensor | None, tokens: Tensor, state: Tensor, wrist: Tensor | None = None,
                     cameras: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, int]:
        """-> (tokens x (B, Lp, D), valid (B, Lp) bool, main image tokens (B, N, D), D_visual valid count).

        images / wrist float (B, 3, S, S) (not read by a `blind` policy: main image tokens None, D = 0; None
        with cameras all False: the camera tokens are zeros that no query reads, main image tokens None);
        tokens (B, L) int64 (0 = padding); state (B, cfg.state_inputs) normalized (read here where
        `state_site` is prefix). The main image tokens are the policy's vision tokens (the credit site of
        Table D.3). cameras: optional (B,) bool, False where a sample's camera tokens are masked out
        (`camera_dropout`); they are then no key and advance no rotary index.
        """
        b, n = tokens.shape[0], self.cfg.num_patches
        parts, main = [], None
        if not self.cfg.blind and images is None:  # cameras off: every camera token is masked, so no tower pass
            if cameras is None or bool(cameras.any()):
                raise ValueError("embed_prefix: images=None needs cameras all False (every camera token masked)")
            blank = self.lang_embed.weight.new_zeros(b, n, self.cfg.width)  # never a key: any value does
            parts = [blank, blank] if self.cfg.wrist else [blank]
        elif not self.cfg.blind:
            cams = images if wrist is None else torch.cat((images, wrist))
            visual = self.vision_proj(self.vision(cams))  # one tower pass for both cameras
            main = visual[:b]
            parts = [visual[:b], visual[b:]] if wrist is not None else [main]
        lang = self.lang_embed(tokens)
        own_state = [self.state_proj(state)[:, None]] if self.cfg.state_site == "prefix" else []
        x = torch.cat([*parts, lang, *own_state], dim=1)
        n_visual = n * len(parts)
        seen = torch.ones(b, n_visual, dtype=torch.bool, device=x.device)
        if cameras is not None:
            seen = seen & cameras.to(x.device)[:, None]
        valid = torch.cat((seen, tokens != 0, torch.ones(b, len(own_state), dtype=torch.bool, device=x.device)), dim=1)
        return x, valid, main, n_visual

    def positions(self, valid: Tensor, n_visual: int) -> tuple[Tensor, Tensor | None, Tensor]:
        """RoPE indices (prefix (B, Lp), special (B, M) or None, suffix (B, H)), Appendix F.3.

        Prefix: cumsum(valid) - 1. Special, native: right after the valid prefix tokens (so the offset to
        main patch k is D + n_lang + 1, changing with the prompt); anchored: D + k (offset D = n_visual
        for every prompt). Suffix: after the largest prefix or special index, so it follows the prefix
        under either scheme; training and inference call this one function.
        """
        prefix = (valid.cumsum(dim=1) - 1).clamp_min(0)
        count = valid.sum(dim=1, keepdim=True)  # (B, 1) valid prefix tokens
        special, last = None, count - 1
        m = self.cfg.n_special
        if m:
            scheme = "anchored" if self.cfg.interface == "anchored_full" else "native"
            special = special_positions(scheme, m, n_visual, native_start=count, device=valid.device)
            special = special.expand(valid.shape[0], m) if special.dim() == 1 else special
            last = torch.maximum(last, special.max(dim=1, keepdim=True).values)
        suffix = last + 1 + torch.arange(self.cfg.suffix_length, device=valid.device)
        return prefix, special, suffix

    def _rope(self, positions: Tensor, flat: bool = False):  # (B, L) -> cos, sin (B, 1, L, dh / 2)
        """Rotary angles of positions (B, L); flat=True: as a `FlatRope` for q and k together (inference)."""
        cos, sin = rope_angles(positions, self.cfg.width // self.cfg.heads, self.cfg.rope_base)
        return flat_rope(cos[:, None], sin[:, None], 2 * self.cfg.heads) if flat else (cos[:, None], sin[:, None])

    def run_prefix(self, x: Tensor, valid: Tensor, positions: Tensor, tap=None, output: bool = True
                   ) -> tuple[Tensor | None, list]:
        """Prefix transformer: -> (final-normed prefix tokens (B, Lp, D), per-layer prefix (k, v)).

        tap: optional `tap(l, x) -> x` called on the prefix tokens x (B, Lp, D) entering block l
        (l = 0: the prefix input) and on the last block's output (l = depth, before the final norm);
        the diagnostics read layer l there (probes) or re-root the graph at it (credit, Appendix D.3).
        With output=False (inference: only the keys and values are read) the last block stops after its
        keys and values, None stands for the tokens, and the rotation runs as a `FlatRope`."""
        if tap is not None and not output:
            raise ValueError("run_prefix: a tap reads the prefix tokens, so it needs output=True")
        rope, kv, mask = self._rope(positions, flat=not output), [], key_mask(valid)
        for layer, blk in enumerate(self.blocks):
            x = x if tap is None else tap(layer, x)
            q, k, v = blk.attn_in(x, rope)
            kv.append((k, v))
            if output or layer + 1 < len(self.blocks):
                x = blk.attn_out(x, attend_masked(q, k, v, mask))
        if not output:
            return None, kv
        x = x if tap is None else tap(len(self.blocks), x)
        return self.norm(x), kv

    def run_special(self, xs: Tensor, kv: list, valid: Tensor, positions: Tensor,
                    attention: list | None = None) -> Tensor:
        """Special tokens through the prefix blocks, reading prefix + special keys: -> (B, M, D) normed.
        `attention`, a list, receives each block's attention probabilities (B, heads, M, Lp + M), keys in
        prefix order (main patches first) then the special tokens (`JointKV.attend`)."""
        rope, joint = self._rope(positions), JointKV(kv, valid, xs.shape[1])
        for i, blk in enumerate(self.blocks):
            xs = blk.attn_out(xs, joint.attend(i, *blk.attn_in(xs, rope), weights=attention))
        return self.norm(xs)

    # ------------------------------------------------------------------ suffix
    def suffix_kv(self, kv: list, valid: Tensor) -> JointKV:
        """The action expert's `JointKV` over one prefix: H action tokens, after the state token where
        `state_site` is expert (pi0's blocks: the state token reads the prefix and itself, not the actions)."""
        n = self.cfg.suffix_length
        if self.cfg.state_site == "prefix":
            return JointKV(kv, valid, n)
        own = torch.ones(n, n, dtype=torch.bool)
        own[0, 1:] = False
        return JointKV(kv, valid, n, own)

    def embed_suffix(self, noisy_actions: Tensor, time: Tensor) -> tuple[Tensor, Tensor | None]:
        """-> (action tokens (B, H, We), time condition (B, We) for the adaptive norms, or None)."""
        x = self.action_in(noisy_actions)
        emb = time_embedding(time, self.cfg.expert_width)
        if self.cfg.time_conditioning == "adanorm":
            return x, self.time_mlp(emb)
        x = self.time_mlp(torch.cat((x, emb[:, None].expand(*x.shape[:2], -1)), dim=-1))
        return x, None

    def run_suffix(self, noisy_actions: Tensor, time: Tensor, joint: JointKV, rope: tuple[Tensor, Tensor],
                   state: Tensor | None = None) -> Tensor:
        """Action expert over the cached prefix keys/values (`suffix_kv`) at the suffix's rotary angles
        (`_rope` of the suffix positions): -> predicted velocity v (B, H, action_dim). time is (B,) or,
        when every sample shares it (inference), (1,): the time condition is then computed once. state
        (B, state_inputs), normalized: read here where `state_site` is expert (its token goes first)."""
        x, cond = self.embed_suffix(noisy_actions, time)
        if self.cfg.state_site == "expert":
            x = torch.cat((self.state_proj(state)[:, None], x), dim=1)
        for i, blk in enumerate(self.expert):
            x = blk.attn_out(x, joint.attend(i, *blk.attn_in(x, rope, cond)), cond)
        h = self.expert_norm(x)
        if self.final_modulation is not None:
            shift, scale = self.final_modulation(cond).chunk(2, dim=-1)
            h = h * (1 + scale[:, None]) + shift[:, None]
        return self.action_out(h[:, -self.cfg.action_horizon:])

    # ------------------------------------------------------------------ losses
    def _inputs(self, images, wrist) -> tuple[Tensor | None, Tensor | None]:
        """Model inputs of the main and wrist cameras (None where the policy does not read them)."""
        device, size = self._device.device, self.cfg.image_size
        if self.cfg.blind or images is None:  # images None: cameras off at inference (`sample_actions`)
            return None, None
        main = to_model_input(images, size, device)
        cam = to_model_input(wrist, size, device) if self.cfg.wrist else None
        if self.cfg.blank_cameras:  # mid-grey frames: the tokens stay, their content goes
            main, cam = torch.full_like(main, 0.5), None if cam is None else torch.full_like(cam, 0.5)
        return main, cam

    def _encode(self, images, tokens, state, wrist, tap=None):
        main, cam = self._inputs(images, wrist)
        device = self._device.device
        cameras = None
        if self.training and self.cfg.camera_dropout:  # the global torch RNG, as the flow noise: resumed exactly
            cameras = torch.rand(tokens.shape[0]) >= self.cfg.camera_dropout
        x, valid, acts, n_visual = self.embed_prefix(main, tokens.to(device), state.to(device), cam, cameras)
        pos = self.positions(valid, n_visual)
        out, kv = self.run_prefix(x, valid, pos[0], tap)
        return main, acts, out, kv, valid, pos

    def flow_loss(self, actions: Tensor, kv: list, valid: Tensor, positions: Tensor,
                  state: Tensor | None = None) -> Tensor:
        """Flow matching (pi0): MSE between the expert's velocity and u = eps - a at x_t = t eps + (1 - t) a.
        With `action_loss="regression"`: MSE between the expert's output from zero inputs at time 1 and a.
        state: the normalized state, read where `state_site` is expert."""
        b = actions.shape[0]
        if self.cfg.action_loss == "regression":
            out = self.run_suffix(torch.zeros_like(actions), torch.ones(b, device=actions.device),
                                  self.suffix_kv(kv, valid), self._rope(positions), state)
            return F.mse_loss(out, actions)
        noise = torch.randn(actions.shape, device=actions.device)
        time = torch.distributions.Beta(1.5, 1.0).sample((b,)).to(actions.device) * 0.999 + 0.001
        t = time[:, None, None]
        v = self.run_suffix(t * noise + (1 - t) * actions, time, self.suffix_kv(kv, valid),
                            self._rope(positions), state)
        return F.mse_loss(v, noise - actions)

    def forecast_pair(self, main: Tensor, future, prefix_out: Tensor, kv: list, valid: Tensor,
                      special_pos: Tensor | None, shuffle: bool = True) -> tuple[Tensor, Tensor]:
        """-> (forecasts r_hat, targets r), each (B, n_targets, Dv), for the chosen interface.
        shuffle=False gives `vision_shuffled` its true targets (what `forecast_skill` scores against);
        training permutes them (sample j learns sample pi(j)'s residual)."""
        cfg = self.cfg
        future = to_model_input(future, cfg.image_size, main.device)
        with torch.no_grad():
            r = residual_target(self.target(main), self.target(future))  # (B, N, Dv), eq. (1)
        if shuffle and cfg.interface == "vision_shuffled":
            r = r[torch.randperm(r.shape[0], device=r.device)]
        if cfg.interface == "special16":
            r = region_pool(r, cfg.regions)
        if self.interface.uses_special:
            special = self.run_special(self.interface.special(main.shape[0]), kv, valid, special_pos)
            r_hat = self.interface(None, special)
        else:
            r_hat = self.interface(prefix_out[:, :cfg.num_patches], None)
        return r_hat, r

    def forecast_terms(self, main: Tensor, future, prefix_out: Tensor, kv: list, valid: Tensor,
                       special_pos: Tensor | None) -> tuple[Tensor, Tensor]:
        """-> (per-target motion-weighted losses (B, n_targets), targets r) for the chosen interface."""
        r_hat, r = self.forecast_pair(main, future, prefix_out, kv, valid, special_pos)
        _, per_target = forecast_loss(r_hat, r, self.cfg.loss_eps)
        return per_target, r

    @torch.no_grad()
    def forecasts(self, images, tokens: Tensor, state: Tensor, future, wrist=None) -> tuple[Tensor, Tensor]:
        """-> (forecasts r_hat, true targets r), each (B, n_targets, Dv), of one batch (inputs as in
        `forward`): the route's prediction and the residual it should predict, never permuted."""
        if not self.cfg.forecasts:
            raise UserError("forecasts: the 'none' policy has no forecast route")
        main, _, out, kv, valid, pos = self._encode(images, tokens, state, wrist)
        return self.forecast_pair(main, future, out, kv, valid, pos[1], shuffle=False)

    def forward(self, images, tokens: Tensor, state: Tensor, actions: Tensor, wrist=None,
                future=None) -> tuple[Tensor, dict]:
        """-> (flow-matching loss + lambda L_fut, loss_dict) for one training batch.

        images / wrist / future: uint8 (B, S, S, 3) main camera at t, wrist camera at t, main camera at
        t + h; tokens (B, L) int64; state (B, cfg.state_inputs) and actions (B, H, action_dim) normalized.
        """
        main, _, out, kv, valid, pos = self._encode(images, tokens, state, wrist)
        device = self._device.device
        action_loss = self.flow_loss(actions.to(device), kv, valid, pos[2], state.to(device))
        parts = {"action_loss": action_loss.detach()}
        loss = action_loss
        if self.cfg.forecasts:
            if future is None:
                raise UserError(f"interface {self.cfg.interface!r} forecasts: the batch needs the future frame")
            per_target, r = self.forecast_terms(main, future, out, kv, valid, pos[1])
            fut = per_target.mean()
            loss = action_loss + self.cfg.forecast_weight * fut
            parts.update(forecast_loss=fut.detach(), per_target=per_target.detach(),
                         residual_norm=r.norm(dim=-1).mean())
        parts["loss"] = loss.detach()
        return loss, parts

    def credit_terms(self, images, tokens: Tensor, state: Tensor, future, wrist=None,
                     layer: int = 0) -> tuple[Tensor, Tensor]:
        """-> (main image tokens (B, N, D) at prefix layer `layer`, a leaf of the loss's graph; per-target
        forecast losses (B, n_targets)). layer 0: the prefix input (after the vision projection, before
        the prefix transformer); layer l: the main-camera outputs of block l (Table D.3). The tokens are
        re-rooted (detached, then the rest of the prefix is concatenated back onto them), so the gradient
        is the one through the blocks after l, whether or not the weights require gradients."""
        if not self.cfg.forecasts:
            raise UserError("credit: the 'none' policy has no forecast loss to attribute")
        if not 0 <= layer <= self.cfg.depth:
            raise UserError(f"credit: layer {layer} is outside 0..{self.cfg.depth} (the prefix depth)")
        if layer == self.cfg.depth and self.interface.uses_special:
            raise UserError(f"credit: layer {layer} (the last block's output) reaches no special token; "
                            f"{self.cfg.interface!r} reads the main tokens through layers 0..{layer - 1}")
        n, found = self.cfg.num_patches, []

        def tap(at: int, x: Tensor) -> Tensor:
            if at != layer:
                return x
            found.append(x[:, :n].detach().requires_grad_(True))  # the root, so frozen weights audit too
            return torch.cat((found[0], x[:, n:]), dim=1)

        main, _, out, kv, valid, pos = self._encode(images, tokens, state, wrist, tap)
        per_target, _ = self.forecast_terms(main, future, out, kv, valid, pos[1])
        return found[0], per_target

    @torch.no_grad()
    def prefix_tokens(self, images, tokens: Tensor, state: Tensor, wrist=None,
                      layers=None) -> dict[int, Tensor]:
        """Main-camera tokens {l: (B, N, D)} at prefix layers `layers` (default 0..depth; 0 the prefix
        input, l the output of block l before the final norm), for the layer probes (Appendix D.4)."""
        if self.cfg.blind:
            raise UserError("probes: a blind policy has no main-camera tokens to probe")
        layers = range(self.cfg.depth + 1) if layers is None else layers
        bad = [x for x in layers if not 0 <= x <= self.cfg.depth]
        if bad:
            raise UserError(f"probes: layers {bad} are outside 0..{self.cfg.depth} (the prefix depth)")
        n, out = self.cfg.num_patches, {}

        def tap(at: int, x: Tensor) -> Tensor:
            if at in layers:
                out[at] = x[:, :n]
            return x

        self._encode(images, tokens, state, wrist, tap)
        return {x: out[x] for x in layers}

    @torch.no_grad()
    def update_target(self) -> None:
        """One EMA step of the target vision tower after an optimizer step (none: nothing to do)."""
        if self.target is not None:
            self.target.update(self.vision)

    # ------------------------------------------------------------------ inference
    @torch.inference_mode()
    def sample_actions(self, images, tokens: Tensor, state: Tensor, noise: Tensor, wrist=None,
                       num_steps: int | None = None, cameras: Tensor | None = None) -> Tensor:
        """Euler integration of the flow from noise (B, H, action_dim) at t = 1 to actions at t = 0
        (`action_loss="regression"`: the expert's one pass from zeros at time 1; the noise is not read).

        The prefix is computed once, and only as far as its per-layer keys and values (nothing at
        inference reads its output tokens; special tokens are never run, since nothing reads them), over
        the instructions' longest length (`trim_padding`). Every Euler step reuses those keys and values in
        place (`JointKV`), the suffix's rotary angles, and one time condition for the whole batch (all
        samples share the step's time). cameras: optional (B,) bool, False where a sample's camera tokens
        are masked out, as `camera_dropout` masks them in training (an ablation: the policy without its
        images); with every sample's cameras off, images and wrist may be None, and the tower is not run.
        Returns normalized actions (B, H, action_dim).
        """
        main, cam = self._inputs(images, wrist)
        device = self._device.device
        tokens, state = trim_padding(tokens.to(device)), state.to(device)
        x, valid, _, n_visual = self.embed_prefix(main, tokens, state, cam, cameras)
        pos = self.positions(valid, n_visual)
        _, kv = self.run_prefix(x, valid, pos[0], output=False)
        joint, rope = self.suffix_kv(kv, valid), self._rope(pos[2])  # 16 rows: per head is faster
        if self.cfg.action_loss == "regression":  # one pass; the noise is not read
            return self.run_suffix(torch.zeros_like(noise, device=device), torch.ones(1, device=device), joint,
                                   rope, state)
        steps = int(num_steps or self.cfg.num_steps)
        x, dt = noise.to(device), -1.0 / steps
        for i in range(steps):
            time = torch.full((1,), 1.0 + i * dt, device=x.device)
            x = x + dt * self.run_suffix(x, time, joint, rope, state)
        return x
