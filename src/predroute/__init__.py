"""predroute: where a forecast loss enters a policy, and whether its credit reaches the visual stream.

Layers (data flows down): data -> models -> interfaces -> objective (targets) -> routing -> training
-> diagnostics -> evaluation (stats, reports). See DESIGN.md in the project docs.
"""

__version__ = "0.1.0"
