"""Data sources (the embedded tabletop benchmark, later real LIBERO) and the one Episode/Clip schema."""

from predroute.data.schema import Episode, GroundTruth

__all__ = ["Episode", "GroundTruth"]
