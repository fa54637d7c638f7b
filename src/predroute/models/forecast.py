"""The controlled forecasting model of RQ1/RQ2 (Sections 3-4; Appendix B.1, B.4, C.2-C.4, F).

`ForecastModel` composes the visual stream (`models.vit`), an optional special-token stream, one
prediction interface (`predroute.interfaces`), one target encoder (`predroute.targets`) and the
motion-weighted loss (`predroute.objective`). One training step reads top to bottom (I-JEPA style):

    y = target(cat(o_t, o_{t+h}))       # one batched no_grad forward for both frames
    r = sg(y_{t+h} - y_t)               # residual targets, eq. (1)
    r^ = H(z(encode(o_t)))              # interface-selected tokens z_i, token-wise head
    loss, per_target = L_fut(r^, r)     # motion-weighted squared error
    ... optimizer step ...; model.update_target()   # EMA step (no-op for frozen teachers)

Randomness: `build_model(cfg, seed)` draws the initialization from `seed`; the shuffled routes draw
one permutation per sample and step from `model.route_generator` (seeded by cfg.route_seed); save
its `get_state()` for an exact resume. Diagnostics (`credit_terms`) use their own fixed generator.
"""

from __future__ import annotations

import torch
import torch.nn as nn
from torch import Tensor

from predroute.errors import UserError
from predroute.interfaces import PredictionInterface, special_positions
from predroute.models.config import (  # noqa: F401 - the config and presets are also importable from here
    CPU_MODEL,
    MODEL_PRESETS,
    PAPER_MODEL,
    SMOKE_MODEL,
    ForecastModelConfig,
    config_from_json,
    load_visual_stream,
    visual_stream,
)
from predroute.models.images import as_float_images, resize_images
from predroute.models.vit import TwoStreamEncoder, seeded_init
from predroute.objective import forecast_loss
from predroute.targets import build_target, residual_target


def build_model(cfg: ForecastModelConfig, seed: int | None = None) -> ForecastModel:
    """ForecastModel for cfg; with `seed`, the initialization is drawn from it (global RNG untouched)."""
    return seeded_init(lambda: ForecastModel(cfg), seed)


class ForecastModel(nn.Module):
    """Visual stream + prediction interface + target encoder + motion-weighted loss."""

    def __init__(self, cfg: ForecastModelConfig):
        super().__init__()
        self.cfg = cfg
        visual = visual_stream(cfg)
        self.encoder = TwoStreamEncoder(visual, cfg.untied, cfg.isolate_special, cfg.attn_route, cfg.mlp_ratio)
        self.target = build_target(cfg.target, visual, visual.grid, cfg.ema_momentum, cfg.target_dim,
                                   cfg.teacher_image_size)
        self.interface = PredictionInterface(cfg.interface, visual.num_patches, cfg.width, self.target.dim, cfg.gamma)
        n = visual.num_patches
        self.register_buffer("special_pos", special_positions(cfg.special_index, n, n), persistent=False)
        self.route_generator = torch.Generator().manual_seed(cfg.route_seed)
        # (rank, world size) of a data-parallel run: every rank draws the shuffled routes' permutations
        # for the whole global batch and keeps its own block, so DDP equals one process (train.loop sets it)
        self.route_shard = (0, 1)
        self.cpu_chunk_tokens = 4096  # see _chunks; 0 = never split the batch

    # ------------------------------------------------------------------ interface gamma
    @property
    def interface_gamma(self) -> float:
        """Aligned-path strength gamma; set it to 0 at evaluation to switch the path off (Appendix C.2)."""
        return self.interface.gamma

    @interface_gamma.setter
    def interface_gamma(self, value: float) -> None:
        if self.cfg.interface != "aligned" and value != 0.0:
            raise UserError(f"interface_gamma: only the aligned interface has a path (this is {self.cfg.interface!r})")
        self.interface.gamma = float(value)

    # ------------------------------------------------------------------ pieces
    def _images(self, images) -> Tensor:  # any accepted batch -> float (B, 3, S, S) on the model device
        return resize_images(as_float_images(images, self.special_pos.device), self.cfg.image_size)

    def _perm(self, batch: int, generator: torch.Generator | None = None) -> Tensor | None:
        """(B, N) permutation for the shuffled routes: training draws from route_generator, every
        other entry point from a fixed generator so it neither varies nor consumes training draws."""
        if "shuffle" not in (self.cfg.readout_route, self.cfg.attn_route):
            return None
        from predroute.routing import draw_permutation

        if generator is None:
            generator = torch.Generator().manual_seed(self.cfg.route_seed)
        rank, world = self.route_shard
        perm = draw_permutation(batch * world, self.cfg.num_patches, generator)[rank * batch:(rank + 1) * batch]
        return perm.to(self.special_pos.device)

    def _streams(self, acts: Tensor, perm: Tensor | None, need_weights: bool = False,
                 final_norm: bool = True) -> dict:
        special = self.interface.special(acts.shape[0]) if self.interface.uses_special else None
        return self.encoder(acts, special, self.special_pos if special is not None else None, perm,
                            need_weights, final_norm)

    def readout_tokens(self, acts: Tensor, perm: Tensor | None = None, final_norm: bool = True) -> Tensor:
        """z (B, N, D) as a function of the first-block input acts (B, N, D) (Appendix F.1, eq. F.1).

        `final_norm=False` reads the residual streams before the final norms (Appendix F.4's X^(L)).
        """
        out = self._streams(acts, perm, final_norm=final_norm)
        return self.interface.readout_tokens(out["visual"], out["special"], self.cfg.readout_route, perm)

    def _chunks(self, batch: int, tokens: int) -> list[slice]:
        """Sample slices processed together. On the CPU, blocks of about `cpu_chunk_tokens` tokens keep
        a layer's activations near the cache; elsewhere the whole batch. At the cpu preset (one thread),
        4096 tokens runs the target pass of each frame set (64 frames) and the online pass whole
        (vision) or in two blocks (special); timed in interleaved rounds it made the step 3-5% faster
        than 2048 and matched no split, though in one benchmark run the gap is within this machine's
        noise (`benchmarks/train_step.py --chunks 2048,0`). The result does not depend on it beyond
        fp32 rounding."""
        if self.special_pos.device.type != "cpu" or not self.cpu_chunk_tokens:
            return [slice(0, batch)]
        step = max(1, self.cpu_chunk_tokens // tokens)
        return [slice(i, min(i + step, batch)) for i in range(0, batch, step)]

    def _map_chunks(self, fn, tokens: int, *tensors: Tensor | None) -> Tensor:
        """fn over the sample blocks of `_chunks` (None passes through), concatenated; with one block,
        fn of the tensors themselves (no slicing, no concatenating copy)."""
        chunks = self._chunks(tensors[0].shape[0], tokens)
        if len(chunks) == 1:
            return fn(*tensors)
        return torch.cat([fn(*(None if t is None else t[c] for t in tensors)) for c in chunks])

    def _targets(self, raw_t: Tensor, raw_th: Tensor) -> Tensor:  # (B, 3, H, W) x 2 -> r (B, N, Dt)
        # From the frames as given: a teacher with its own input size (224) resizes from the source.
        size, n = self.target.image_size, self.cfg.num_patches
        with torch.no_grad():
            y_t, y_th = (self._map_chunks(self.target, n, resize_images(raw, size)) for raw in (raw_t, raw_th))
        return residual_target(y_t, y_th)

    def _loss_terms(self, obs_t, obs_th, generator: torch.Generator | None) -> tuple[Tensor, Tensor, Tensor]:
        device = self.special_pos.device
        raw_t, raw_th = as_float_images(obs_t, device), as_float_images(obs_th, device)
        r = self._targets(raw_t, raw_th)
        acts = self.encoder.visual.embed(resize_images(raw_t, self.cfg.image_size))
        perm = self._perm(acts.shape[0], generator)
        n_tokens = self.cfg.num_patches * (2 if self.interface.uses_special else 1)
        # Slices of acts keep acts itself in the graph, so credit_terms differentiates at it.
        r_hat = self._map_chunks(lambda a, p: self.interface.head(self.readout_tokens(a, p)), n_tokens, acts, perm)
        _, per_target = forecast_loss(r_hat, r, self.cfg.loss_eps)
        return acts, per_target, r

    # ------------------------------------------------------------------ contract
    def forward(self, obs_t, obs_th) -> tuple[Tensor, dict]:
        """-> (L_fut, loss_dict) for uint8 (B, H, W, 3) / float (B, 3, H, W) batches at t and t + h.

        loss_dict: "loss" (0-dim), "per_target" (B, N) the motion-weighted per-target losses l_i whose
        mean is L_fut, "residual_norm" (0-dim) mean ||r_i||; all detached.
        """
        _, per_target, r = self._loss_terms(obs_t, obs_th, self.route_generator)
        loss = per_target.mean()
        return loss, {"loss": loss.detach(), "per_target": per_target.detach(),
                      "residual_norm": r.norm(dim=-1).mean()}

    @torch.no_grad()
    def update_target(self) -> None:
        """One EMA step of the target encoder after an optimizer step (no-op for frozen teachers)."""
        self.target.update(self.encoder.visual)

    def prepare(self, frames) -> None:
        """Fit what a frozen teacher needs on training frames uint8 (n, H, W, 3) (PCA; no-op for EMA)."""
        self.target.prepare(frames)

    def encode(self, images) -> dict:
        """-> dict(visual=(B, N, D) final-normed patch tokens, special=(B, M, D) or None)."""
        acts = self.encoder.visual.embed(self._images(images))
        out = self._streams(acts, self._perm(acts.shape[0]))
        return {"visual": out["visual"], "special": out["special"]}

    def target_features(self, images) -> Tensor:  # -> y (B, N, Dt), target space
        return self.target(resize_images(as_float_images(images, self.special_pos.device), self.target.image_size))

    def predict_residual(self, images) -> Tensor:  # -> r^ (B, N, Dt) from the current frame
        acts = self.encoder.visual.embed(self._images(images))
        return self.interface.head(self.readout_tokens(acts, self._perm(acts.shape[0])))

    def credit_terms(self, obs_t, obs_th) -> tuple[Tensor, Tensor]:
        """-> (acts (B, N, D) first-block input in the graph, per-target losses (B, N)) (Appendix C.1)."""
        acts, per_target, _ = self._loss_terms(obs_t, obs_th, None)
        return acts, per_target

    @torch.no_grad()
    def attention_maps(self, images) -> list[Tensor]:
        """One (B, heads, L, L) softmax map per block; L = N (+ M), patches first (untied: per stream)."""
        acts = self.encoder.visual.embed(self._images(images))
        out = self._streams(acts, self._perm(acts.shape[0]), need_weights=True)
        return out["attn"]
