"""The forecasting model's config and its visual stream, alone (Table B.1 shapes; Appendix B.4).

Split from `models.forecast` so that `predroute.targets` (whose frozen-run teacher loads the visual
stream of a saved run) and any other model built on the targets (the VLA policy) import it without
importing the forecasting model, which itself imports the targets.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from predroute.errors import UserError, check_number
from predroute.io import read_json
from predroute.names import READOUT_SITES, ROUTES, SPECIAL_INDEX

if TYPE_CHECKING:  # torch only where a model is built, so that configs (and flag checks) stay light
    from predroute.models.vit import VisionTransformer


@dataclass(frozen=True)
class ForecastModelConfig:
    """Shape, interface, target and interventions of one controlled forecasting model."""

    image_size: int = 128  # input side S: every entry point area-resizes frames to S x S
    patch_size: int = 16  # patch side p; the token grid is (S/p) x (S/p), N = (S/p)^2
    depth: int = 12  # Transformer blocks (per stream when untied)
    width: int = 192  # token width D
    heads: int = 3  # attention heads (D/heads must be even under RoPE)
    mlp_ratio: float = 4.0  # MLP hidden width = mlp_ratio * D
    positions: str = "learned"  # "learned" absolute embeddings | "rope" (1-D, raster patch order)
    rope_base: float = 10000.0  # RoPE frequency base
    interface: str = "vision"  # readout site: "vision" | "special" | "aligned" (Sections 3.2, 4)
    gamma: float = 0.2  # aligned-path strength (aligned only; Table C.2's moderate path)
    special_index: str = "learned"  # special-token RoPE index: "learned" (shared) | "anchored" (N+i) | "native"
    untied: bool = False  # separate blocks and final norm for the special stream (Appendix C.3)
    isolate_special: bool = False  # patch queries do not read special tokens (always so when untied)
    horizon: int = 24  # h: frames between the current and the future observation
    target: str = "ema"  # "ema" | "frozen-run:DIR" | "frozen-encoder:PATH" (Appendix B.4)
    ema_momentum: float = 0.996  # m of the momentum target encoder
    target_dim: int = 0  # PCA dims of a frozen-encoder teacher; 0 = width
    teacher_image_size: int = 224  # input side of a frozen-encoder teacher
    readout_route: str = "native"  # backward route of the visual tokens the head reads (C.1, C.4)
    attn_route: str = "native"  # backward route of patch K/V read by special queries (C.3)
    route_seed: int = 0  # seed of the shuffled routes' permutations
    loss_eps: float = 1e-6  # eps of the motion-weight normalization (predroute.objective)

    def __post_init__(self) -> None:
        self._check_numbers()
        _check_choice("positions", self.positions, ("learned", "rope"))
        _check_choice("interface", self.interface, READOUT_SITES)
        _check_choice("special_index", self.special_index, SPECIAL_INDEX)
        _check_choice("readout_route", self.readout_route, ROUTES)
        _check_choice("attn_route", self.attn_route, ROUTES)
        if self.image_size % self.patch_size:
            raise UserError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if self.width % self.heads or (self.positions == "rope" and (self.width // self.heads) % 2):
            raise UserError(f"width {self.width} must split into {self.heads} heads (of even size under RoPE)")
        if self.special_index != "learned" and self.positions != "rope":
            raise UserError(f"special_index={self.special_index!r} is a RoPE index: it needs positions='rope'")
        special = self.interface != "vision"
        if (self.untied or self.attn_route != "native") and not special:
            raise UserError("untied / attn_route act on the special-token stream: use interface special or aligned")
        if self.readout_route != "native" and self.interface == "special":
            raise UserError("readout_route acts on the visual tokens the head reads: use interface vision or aligned")

    def _check_numbers(self) -> None:
        """Every numeric field finite and in range (issue 18): a NaN gamma trained to a NaN model."""
        where = "ForecastModelConfig."
        for name in ("image_size", "patch_size", "depth", "width", "heads", "horizon", "teacher_image_size"):
            check_number(where + name, getattr(self, name), low=1, integer=True)
        for name in ("target_dim", "route_seed"):
            check_number(where + name, getattr(self, name), low=0, integer=True)
        check_number(where + "mlp_ratio", self.mlp_ratio, low=0, low_open=True)
        check_number(where + "rope_base", self.rope_base, low=1, low_open=True)
        check_number(where + "gamma", self.gamma, low=0)
        check_number(where + "ema_momentum", self.ema_momentum, low=0, high=1)
        check_number(where + "loss_eps", self.loss_eps, low=0, low_open=True)

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2


def _check_choice(field: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise UserError(f"ForecastModelConfig.{field}: got {value!r}, expected one of {', '.join(choices)}")


# Model shapes of the named presets (predroute.train.presets builds on these).
PAPER_MODEL = ForecastModelConfig(image_size=128, patch_size=16, depth=12, width=192, heads=3)
CPU_MODEL = ForecastModelConfig(image_size=64, patch_size=8, depth=4, width=96, heads=2)
SMOKE_MODEL = ForecastModelConfig(image_size=32, patch_size=8, depth=2, width=32, heads=2, horizon=4)
MODEL_PRESETS = {"paper": PAPER_MODEL, "cpu": CPU_MODEL, "smoke": SMOKE_MODEL}


def visual_stream(cfg: ForecastModelConfig) -> VisionTransformer:
    """The visual-stream ViT of a config (Table B.1 shapes)."""
    from predroute.models.vit import VisionTransformer

    return VisionTransformer(cfg.image_size, cfg.patch_size, cfg.depth, cfg.width, cfg.heads,
                             cfg.positions, cfg.mlp_ratio, cfg.rope_base)


def config_from_json(data: dict, where: str = "config.json") -> ForecastModelConfig:
    """ForecastModelConfig from a JSON dict; unknown keys are an error naming them."""
    names = {f.name for f in dataclasses.fields(ForecastModelConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise UserError(f"{where}: unknown model field(s) {', '.join(unknown)}")
    return ForecastModelConfig(**data)


def load_visual_stream(run_dir: str | Path) -> VisionTransformer:
    """The trained online visual stream of a run directory: `config.json` + `final/model.safetensors`."""
    from safetensors.torch import load_file

    cfg = config_from_json(read_run_model_config(run_dir), f"{run_dir}/config.json")
    weights = Path(run_dir) / "final" / "model.safetensors"
    if not weights.is_file():
        raise UserError(f"frozen-run: {weights} not found (the run has not finished)")
    prefix = "encoder.visual."
    state = {k[len(prefix):]: v for k, v in load_file(str(weights)).items() if k.startswith(prefix)}
    vit = visual_stream(cfg)
    missing, unexpected = vit.load_state_dict(state, strict=False)
    if missing:
        raise UserError(f"frozen-run: {weights} lacks {len(missing)} visual-stream tensors, e.g. {prefix}{missing[0]}")
    return vit


def read_run_model_config(run_dir: str | Path) -> dict:
    """The model section of a run's `config.json` (the resolved TrainConfig, or a bare model config)."""
    data = read_json(Path(run_dir) / "config.json", "run config", "frozen-run: expected a predroute run directory")
    return data.get("model", data)
