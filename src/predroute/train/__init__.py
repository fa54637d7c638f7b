"""Training: named presets, one loop (checkpoints, exact resume, logs, seeds), DDP and launchers.

Imports are lazy so that `predroute --help` and `import predroute.train.presets` stay light.
"""

from __future__ import annotations

__all__ = ["PRESETS", "TrainConfig", "get_preset", "load_run", "train"]


def __getattr__(name: str):
    if name in ("PRESETS", "TrainConfig", "get_preset"):
        from predroute.train import presets

        return getattr(presets, name)
    if name in ("train", "load_run"):
        from predroute.train import loop

        return getattr(loop, name)
    raise AttributeError(name)
