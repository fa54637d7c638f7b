"""Models: the controlled ViT (`vit`, `rope`, `images`) and the forecasting model on it (`forecast`).

The prediction interfaces, targets and loss live one layer down (`predroute.interfaces`,
`predroute.targets`, `predroute.objective`) so that the VLA reuses them unchanged. The names below
resolve lazily, so that importing `predroute.models.images` (as the targets do) does not import the
forecasting model, which itself imports the targets.
"""

from __future__ import annotations

_FORECAST = ("CPU_MODEL", "MODEL_PRESETS", "PAPER_MODEL", "SMOKE_MODEL", "ForecastModel", "ForecastModelConfig",
             "build_model")
__all__ = list(_FORECAST)


def __getattr__(name: str):
    if name in _FORECAST:
        from predroute.models import forecast

        return getattr(forecast, name)
    raise AttributeError(f"module 'predroute.models' has no attribute {name!r}")
