"""Training configurations and the named presets (Appendix B.1, Table B.1).

`TrainConfig` holds everything one forecasting run needs: the model (`ForecastModelConfig`), the
optimisation of Table B.1 (AdamW, lr 1e-3, weight decay 0.05, 200 warm-up steps then cosine decay),
the data, and the bookkeeping (checkpoints, logs, threads). Presets are named entries of `PRESETS`
(openpi's `_CONFIGS_DICT` pattern); change a field with `dataclasses.replace(get_preset("cpu"), ...)`.

- `paper`: the paper's setting, for a GPU: 128x128 input, 16x16 patches (8x8 grid), 12 blocks of
  width 192 with 3 heads, batch 128, 4,000 steps, 500 tabletop `object` episodes at 128x128.
- `cpu`: the same 8x8 token grid at 64x64 input with 8x8 patches, 4 blocks of width 96 with 2 heads,
  batch 64, 1,000 steps, on 200 generated episodes at 64x64. 64x64 is the model's own input size, so
  no frame is rendered at a resolution the model throws away. 200 episodes give 180 training
  episodes with 21,240 clip starts (mean length 143 frames): the 64,000 clips that 1,000 steps of 64
  draw visit each about 3 times, a multi-epoch regime like the paper's (4,000 x 128 draws over the
  ~50k clips of 450 episodes, about 10 visits), where 500 episodes would give barely one pass; the
  episodes take ~350 MB of memory (190 MB cached) and under a minute to generate (~0.15 s each).
- `smoke`: a two-block 32x32 model on a handful of tiny episodes; finishes in seconds (tests).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass
from pathlib import Path

from predroute.errors import UserError, check_number
from predroute.io import atomic_json, read_json
from predroute.models.config import MODEL_PRESETS, ForecastModelConfig
from predroute.policies.config import PolicyConfig


@dataclass(frozen=True)
class TrainConfig:
    """One forecasting run: model, optimisation (Table B.1), data and bookkeeping."""

    model: ForecastModelConfig  # encoder, interface, target and horizon
    steps: int = 4000  # optimizer steps
    batch_size: int = 128  # global batch: clips per optimizer step, split evenly over DDP ranks
    lr: float = 1e-3  # peak AdamW learning rate, reached at the end of warm-up
    weight_decay: float = 0.05  # AdamW decoupled weight decay, on Linear/Conv weight matrices only
    betas: tuple[float, float] = (0.9, 0.999)  # AdamW moment coefficients (PyTorch defaults)
    warmup: int = 200  # linear warm-up steps before the cosine decay to 0 at `steps`
    seed: int = 0  # training seed: initialisation, clip order, every other random draw
    horizon: int = 24  # h: frames between the current and the future observation (== model.horizon)
    data: str | None = None  # LIBERO-layout HDF5 file or folder; None = generate the tabletop suite
    data_suite: str = "object"  # tabletop suite generated when `data` is None
    data_episodes: int = 500  # episodes generated when `data` is None (every tenth held out); a file is read whole
    data_size: int = 128  # frame side in pixels: generated at this size, or area-resized to it on reading
    data_seed: int = 0  # seed of the generated episodes (shared by all training seeds)
    prepare_frames: int = 1024  # training frames handed to model.prepare (PCA of a frozen teacher)
    device: str = "auto"  # "auto" (CUDA when present), "cpu" or "cuda"
    num_threads: int = 1  # torch intra-op threads per process; 0 leaves torch's default
    checkpoint_every: int = 500  # steps between checkpoints (resume points)
    keep_checkpoints: int = 2  # most recent checkpoints kept on disk
    log_every: int = 10  # steps between lines of metrics.jsonl

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "checkpoint_every", "log_every", "keep_checkpoints", "horizon",
                     "data_episodes", "data_size"):
            check_number(f"TrainConfig.{name}", getattr(self, name), low=1, integer=True)
        for name in ("warmup", "seed", "data_seed", "prepare_frames", "num_threads"):
            check_number(f"TrainConfig.{name}", getattr(self, name), low=0, integer=True)
        check_number("TrainConfig.lr", self.lr, low=0, low_open=True)
        check_number("TrainConfig.weight_decay", self.weight_decay, low=0)
        if len(self.betas) != 2:
            raise UserError(f"TrainConfig.betas: expected two coefficients, got {self.betas}")
        for beta in self.betas:
            check_number("TrainConfig.betas", beta, low=0, high=1, high_open=True)
        model_h = getattr(self.model, "horizon", self.horizon)
        if model_h != self.horizon:
            raise UserError(
                f"TrainConfig.horizon ({self.horizon}) must equal model.horizon ({model_h}): "
                "the clips and the targets use the same h"
            )
        if self.device not in ("auto", "cpu", "cuda"):
            raise UserError(f"TrainConfig.device: expected auto, cpu or cuda, got {self.device!r}")


PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(
        model=MODEL_PRESETS["paper"],  # 128x128, 16x16 patches, 12 blocks x 192, 3 heads
        steps=4000, batch_size=128, data_episodes=500, data_size=128, checkpoint_every=500,
    ),
    "cpu": TrainConfig(
        model=MODEL_PRESETS["cpu"],  # 64x64, 8x8 patches, 4 blocks x 96, 2 heads
        steps=1000, batch_size=64, data_episodes=200, data_size=64, checkpoint_every=100,
    ),
    "smoke": TrainConfig(
        model=MODEL_PRESETS["smoke"],  # 32x32, 8x8 patches, 2 blocks x 32, 2 heads, h = 4
        steps=6, batch_size=8, warmup=2, horizon=4, data_episodes=3, data_size=32,
        prepare_frames=16, checkpoint_every=2, log_every=1,
    ),
}


@dataclass(frozen=True, kw_only=True)
class PolicyTrainConfig(TrainConfig):
    """One policy run (RQ3, Appendix D.1): the VLA, its data, and the optimisation and bookkeeping
    fields of TrainConfig (`data_suite`, `data_episodes` and `prepare_frames` are forecast-only)."""

    model: PolicyConfig  # vision tower, prefix transformer, action expert, prediction interface
    kind: str = "policy"  # marks a policy config.json (forecast configs have no kind)
    data_suites: tuple[str, ...] = ("object", "spatial", "goal", "long")  # tabletop suites generated without --data
    demos_per_task: int = 25  # generated demonstrations per task of each suite
    augment_shift: int = 0  # random-shift augmentation: frames translated by up to this many pixels (0: off)
    demo_noise: float = 0.0  # DART: std of the noise added to the expert's executed translation (action units)
    grasp: str = "strict"  # the tabletop world's grasp rule of the generated demonstrations (`World`)
    init_vision: str | None = None  # a forecasting run whose visual stream initializes the vision tower
    freeze_vision: bool = False  # the vision tower is not trained (its pretrained or initial weights kept)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number("PolicyTrainConfig.demos_per_task", self.demos_per_task, low=1, integer=True)
        check_number("PolicyTrainConfig.augment_shift", self.augment_shift, low=0, integer=True)
        check_number("PolicyTrainConfig.demo_noise", self.demo_noise, low=0)
        from predroute.data.tabletop.world import GRASP_RULES

        if self.grasp not in GRASP_RULES:
            raise UserError(f"PolicyTrainConfig.grasp: expected one of {', '.join(GRASP_RULES)}, got {self.grasp!r}")
        if not self.data_suites:
            raise UserError("PolicyTrainConfig.data_suites: expected at least one tabletop suite")
        if self.model.blind and (self.init_vision is not None or self.freeze_vision):
            raise UserError("PolicyTrainConfig: a blind policy has no vision tower to initialize or freeze "
                            "(init_vision / freeze_vision)")


# The policy presets (Appendix D.1). `paper` holds the paper's schedule (10,000 steps, batch 32, peak lr
# 1.2e-4, 200 warm-up, H = 16, h = 16, lambda = 0.1) on a policy sized for one GPU (128x128 cameras, 16x16
# patches, a 12 x 384 vision tower, an 8 x 512 prefix, a 2048-wide head); `cpu` a policy that trains on one
# core in under an hour; `smoke` seconds, for tests.
POLICY_PRESETS: dict[str, PolicyTrainConfig] = {
    "paper": PolicyTrainConfig(
        model=PolicyConfig(image_size=128, patch_size=16, vision_depth=12, vision_width=384, vision_heads=6,
                           width=512, depth=8, heads=8, expert_width=384, head_hidden=2048),
        steps=10_000, batch_size=32, lr=1.2e-4, warmup=200, horizon=16, data_size=128, demos_per_task=50,
        checkpoint_every=1000, weight_decay=1e-10,
    ),
    "cpu": PolicyTrainConfig(
        model=PolicyConfig(),  # 64x64 cameras, 8x8 patches, 4 x 96 tower, 4 x 128 prefix, 4 x 96 expert
        steps=4000, batch_size=32, lr=3e-4, warmup=200, horizon=16, data_size=64, demos_per_task=25,
        checkpoint_every=500,
    ),
    "smoke": PolicyTrainConfig(
        model=PolicyConfig(image_size=32, patch_size=8, vision_depth=1, vision_width=32, vision_heads=2, width=32,
                           depth=2, heads=2, expert_width=32, head_hidden=32, action_horizon=4, horizon=4,
                           num_steps=2, max_lang=16),
        steps=4, batch_size=4, lr=1e-3, warmup=1, horizon=4, data_size=32, demos_per_task=1,
        data_suites=("object",), checkpoint_every=2, log_every=1,
    ),
}


def get_policy_preset(name: str) -> PolicyTrainConfig:
    """The named policy preset; unknown names raise UserError listing the known ones."""
    if name not in POLICY_PRESETS:
        raise UserError(f"unknown policy preset {name!r}: expected one of {', '.join(sorted(POLICY_PRESETS))}")
    return POLICY_PRESETS[name]


def get_preset(name: str) -> TrainConfig:
    """The named preset; unknown names raise UserError listing the known ones."""
    if name not in PRESETS:
        raise UserError(f"unknown preset {name!r}: expected one of {', '.join(sorted(PRESETS))}")
    return PRESETS[name]


def config_to_dict(cfg: TrainConfig) -> dict:
    """JSON-ready dict of the resolved config (nested dataclasses become dicts)."""
    return dataclasses.asdict(cfg)


def config_from_dict(data: dict, cls: type = TrainConfig, where: str = "config"):
    """Inverse of `config_to_dict`: rebuilds nested dataclasses and tuples from JSON values."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise UserError(f"{where}: unknown field(s) {', '.join(unknown)} for {cls.__name__}")
    try:
        return cls(**{k: _from_json(v, hints[k]) for k, v in data.items()})
    except TypeError as err:  # a required field missing, e.g. a config.json without "model"
        raise UserError(f"{where}: {err}") from None


def _from_json(value, hint):
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return config_from_dict(value, hint)
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):  # `X | None`: convert with the first arm that fits
        for arm in typing.get_args(hint):
            if arm is not type(None) and value is not None:
                return _from_json(value, arm)
        return value
    if origin is tuple and isinstance(value, list):
        return tuple(value)
    return value


def save_config(cfg: TrainConfig, path: Path) -> None:
    """Write `cfg` as strict JSON, atomically (every number is finite: `TrainConfig.__post_init__`)."""
    atomic_json(Path(path), config_to_dict(cfg), indent=2, fsync=True, sort_keys=True)


def load_config(path: Path) -> TrainConfig:
    """Read a config.json written by `save_config`."""
    path = Path(path)
    data = read_json(path, "run config", "expected a run directory's config.json")
    cls = PolicyTrainConfig if data.get("kind") == "policy" else TrainConfig
    return config_from_dict(data, cls, where=str(path))
