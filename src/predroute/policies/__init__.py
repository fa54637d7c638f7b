"""The compact pi0.5-style VLA policy of RQ3 (Section 6, Appendix D.1) and its closed-loop runner."""

from predroute.policies.model import INTERFACES, PolicyConfig, VLAPolicy, build_policy

__all__ = ["INTERFACES", "PolicyConfig", "VLAPolicy", "build_policy", "load_policy"]


def load_policy(run_dir, **overrides):
    """The policy of a finished run directory, wrapped for closed-loop evaluation (`runner.PolicyRunner`)."""
    from predroute.policies.runner import load_policy as _load

    return _load(run_dir, **overrides)
