"""The compact pi0.5-style VLA policy of RQ3 (Section 6, Appendix D.1) and its closed-loop runner.

The configuration (`PolicyConfig`, `INTERFACES`) imports without torch; the model and the runner are
imported on first use.
"""

from predroute.policies.config import INTERFACES, PolicyConfig

__all__ = ["INTERFACES", "PolicyConfig", "VLAPolicy", "build_policy", "load_policy"]


def __getattr__(name):
    if name in ("VLAPolicy", "build_policy"):
        from predroute.policies import model

        return getattr(model, name)
    raise AttributeError(f"module 'predroute.policies' has no attribute {name!r}")


def load_policy(run_dir, **overrides):
    """The policy of a finished run directory, wrapped for closed-loop evaluation (`runner.PolicyRunner`)."""
    from predroute.policies.runner import load_policy as _load

    return _load(run_dir, **overrides)
