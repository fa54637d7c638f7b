"""Closed-loop evaluation under perturbations (Section 6, Appendix D.2; issue 14): the environment and
policy protocols, the tabletop backend, the batched rollout runner, per-episode records and Table 1 /
Table D.1."""

from predroute.eval.protocol import BACKENDS, Backend, BatchEnv, Policy, episode_seed, load_backend

__all__ = ["BACKENDS", "Backend", "BatchEnv", "Policy", "episode_seed", "load_backend"]
