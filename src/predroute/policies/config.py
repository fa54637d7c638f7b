"""The policy's configuration (Appendix D.1), importable without torch (flag checks stay fast)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from predroute.errors import UserError

INTERFACES = ("none", "special16", "special_full", "anchored_full", "vision", "vision_shuffled")
TIME_CONDITIONING = ("adanorm", "concat")
ACTION_LOSSES = ("flow", "regression")  # the action expert's objective (`PolicyConfig.action_loss`)
STATE_SITES = ("prefix", "expert")  # where the state token enters (`PolicyConfig.state_site`)
PRECISIONS = ("fp32", "bf16", "int8")  # inference precisions of a trained policy (`runner.PolicyRunner`)
BODIES = 7  # `privileged` state: the most bodies a tabletop task has (goal suite); fewer are zero-padded
BODY_SCALE = 0.1  # metres: `privileged` body offsets from the grip point are divided by this


def bf16_unsupported(device: str) -> str | None:
    """Why bf16 autocast on `device` would be far slower than fp32, or None when it should not be: a CPU
    without bf16 matrix instructions (AVX512-BF16 or AMX-BF16) emulates every bf16 product (measured on
    an AVX2 EPYC: 1.1 GFLOP/s against 67 in fp32, one thread, 512 x 512; `benchmarks/bf16_matmul.py`)."""
    if not str(device).startswith("cpu"):
        return None
    import torch

    caps = torch.cpu.get_capabilities()
    if caps.get("avx512_bf16") or caps.get("amx_bf16"):
        return None
    name = caps.get("cpu_name") or "this CPU"
    return (f"{name} has no bf16 matrix instructions (AVX512-BF16 or AMX-BF16; torch reports "
            f"{torch.backends.cpu.get_cpu_capability()}), so bf16 autocast emulates every matrix product and "
            "runs many times slower than fp32; use --precision fp32 here")


def int8_unsupported(device: str) -> str | None:
    """Why `--precision int8` cannot run on `device`, or None: its integer products (`torch._int_mm` in
    `policies.quantize`) are the CPU's."""
    if str(device).startswith("cpu"):
        return None
    return f"--precision int8: runs on the CPU (--device cpu), not on {device}; use fp32 or bf16 there"


@dataclass(frozen=True)
class PolicyConfig:
    """Shape, interface and losses of one policy (Appendix D.1; `paper` / `cpu` / `smoke` presets)."""

    image_size: int = 64  # camera side S fed to the vision tower (frames are area-resized to it)
    patch_size: int = 8  # vision-tower patch side; N = (S / p)^2 main-camera tokens
    vision_depth: int = 4  # vision-tower blocks
    vision_width: int = 96  # vision-tower width; also the forecast target dimension
    vision_heads: int = 2  # vision-tower heads
    vision_positions: str = "learned"  # vision-tower patch positions: "learned" (absolute) | "sincos" (fixed 2-D)
    width: int = 128  # prefix transformer ("VLM") width
    depth: int = 4  # prefix transformer blocks; the action expert has the same depth
    heads: int = 4  # attention heads of prefix and expert (they share head size for joint attention)
    expert_width: int = 96  # action-expert width
    mlp_ratio: float = 4.0  # MLP hidden width / width, every transformer
    rope_base: float = 10000.0  # RoPE frequency base of the prefix / suffix positions
    vocab_size: int = 512  # word vocabulary capacity (PAD, UNK and training words; more words map to UNK)
    max_lang: int = 24  # language tokens per instruction (padded; longer instructions are cut)
    wrist: bool = True  # the eye-in-hand camera enters the prefix
    state_dim: int = 7  # proprioceptive state (eef xyz, axis-angle, gripper opening)
    state_history: int = 0  # k > 0: the state token also reads the state's change over the last k steps
    state_site: str = "prefix"  # "prefix" (pi0.5: a prefix token) | "expert" (pi0: the action expert's first token)
    blind: bool = False  # no camera enters the prefix (language and state only): an ablation, interface none only
    blank_cameras: bool = False  # the camera frames are replaced by grey (training and inference): tokens, no content
    camera_dropout: float = 0.0  # training only: share of samples whose camera tokens are masked out (interface none)
    privileged: bool = False  # oracle perception, an instrument: the state token also reads every body's centre
    #   relative to the gripper from the simulator (`normalize.body_features`), so perception is solved for it
    action_dim: int = 7  # LIBERO delta end-effector actions
    action_horizon: int = 16  # H: actions per chunk
    time_conditioning: str = "adanorm"  # "adanorm" (pi0.5) | "concat" (pi0)
    num_steps: int = 10  # Euler steps of the flow at inference
    action_loss: str = "flow"  # "flow" (pi0's flow matching) | "regression" (MSE on the chunk, no noise)
    interface: str = "none"  # prediction interface, one of INTERFACES
    horizon: int = 16  # h: frames between the current and the forecast main-camera frame
    forecast_weight: float = 0.1  # lambda: weight of L_fut added to the flow-matching loss
    head_hidden: int = 256  # hidden width of the token-shared MLP prediction head (2048 at paper scale)
    regions: int = 16  # region-pooled targets of special16 (4 x 4)
    ema_momentum: float = 0.996  # m of the EMA target vision tower
    loss_eps: float = 1e-6  # eps of the motion weights (predroute.objective)

    def __post_init__(self) -> None:
        if self.interface not in INTERFACES:
            raise UserError(f"PolicyConfig.interface: got {self.interface!r}, expected one of {', '.join(INTERFACES)}")
        if self.time_conditioning not in TIME_CONDITIONING:
            raise UserError(f"PolicyConfig.time_conditioning: got {self.time_conditioning!r}, "
                            f"expected one of {', '.join(TIME_CONDITIONING)}")
        if self.action_loss not in ACTION_LOSSES:
            raise UserError(f"PolicyConfig.action_loss: got {self.action_loss!r}, expected one of {', '.join(ACTION_LOSSES)}")
        if self.state_site not in STATE_SITES:
            raise UserError(f"PolicyConfig.state_site: got {self.state_site!r}, expected one of {', '.join(STATE_SITES)}")
        if self.blind and self.interface != "none":
            raise UserError(f"PolicyConfig.blind: a blind policy has no camera to forecast, so its interface must "
                            f"be 'none', not {self.interface!r}")
        if self.blank_cameras and (self.blind or self.interface != "none"):
            raise UserError("PolicyConfig.blank_cameras: grey frames leave nothing to forecast and nothing for "
                            f"blind to remove; it needs interface 'none' (got {self.interface!r}) and blind off")
        if not 0.0 <= self.camera_dropout < 1.0:
            raise UserError(f"PolicyConfig.camera_dropout: expected a share in [0, 1), got {self.camera_dropout}")
        if self.camera_dropout and self.interface != "none":
            raise UserError(f"PolicyConfig.camera_dropout: a forecast is read from the camera tokens, so camera "
                            f"dropout needs interface 'none', not {self.interface!r}")
        if self.image_size % self.patch_size:
            raise UserError(f"PolicyConfig: image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if self.width % self.heads or (self.width // self.heads) % 2:
            raise UserError(f"PolicyConfig: width {self.width} must split into {self.heads} heads of even size (RoPE)")
        if self.vision_positions not in ("learned", "sincos"):
            raise UserError(f"PolicyConfig.vision_positions: got {self.vision_positions!r}, expected learned or sincos")
        if self.vision_positions == "sincos" and self.vision_width % 4:
            raise UserError(f"PolicyConfig: vision_positions=sincos needs vision_width a multiple of 4, got {self.vision_width}")
        if self.vision_width % self.vision_heads:
            raise UserError(f"PolicyConfig: vision_width {self.vision_width} must split into {self.vision_heads} heads")
        if not math.isfinite(self.forecast_weight) or self.forecast_weight < 0:
            raise UserError(f"PolicyConfig.forecast_weight: expected a finite number >= 0, got {self.forecast_weight}")
        if not 0.0 <= self.ema_momentum <= 1.0:
            raise UserError(f"PolicyConfig.ema_momentum: expected a value in [0, 1], got {self.ema_momentum}")
        for name in ("mlp_ratio", "rope_base"):
            if not math.isfinite(getattr(self, name)) or getattr(self, name) <= 0:
                raise UserError(f"PolicyConfig.{name}: expected a finite number > 0, got {getattr(self, name)}")
        if not isinstance(self.state_history, int) or self.state_history < 0:
            raise UserError(f"PolicyConfig.state_history: expected an integer >= 0 (steps; 0: off), got {self.state_history!r}")
        for name in ("action_horizon", "num_steps", "horizon", "max_lang", "depth", "vision_depth", "width",
                     "heads", "vision_width", "vision_heads", "expert_width", "image_size", "patch_size",
                     "vocab_size", "state_dim", "action_dim", "regions"):
            if getattr(self, name) < 1:
                raise UserError(f"PolicyConfig.{name}: expected a positive integer, got {getattr(self, name)}")

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def state_inputs(self) -> int:
        """Width of the state token's input: the state, with `state_history` its change (`with_history`),
        with `privileged` the simulator's bodies (`normalize.body_features`)."""
        return self.state_dim * (2 if self.state_history else 1) + (BODIES * 4 if self.privileged else 0)

    @property
    def suffix_length(self) -> int:
        """Tokens of the action expert: the H action tokens, after the state token where `state_site` is expert."""
        return self.action_horizon + (self.state_site == "expert")

    @property
    def forecasts(self) -> bool:
        return self.interface != "none"

    @property
    def n_special(self) -> int:
        """M: 16 region tokens, N patch tokens, or none (vision and none interfaces)."""
        return {"special16": self.regions, "special_full": self.num_patches,
                "anchored_full": self.num_patches}.get(self.interface, 0)
