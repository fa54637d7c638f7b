"""The policies every evaluation can measure beside a trained one: the scripted expert (the ceiling,
from the backend) and a uniform-random policy (the floor), and `open_policy`, which resolves
`--policy expert|random` or a run directory (Section 6; issue 14)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from predroute.errors import UserError
from predroute.eval.protocol import ACTION_DIM, Backend, BatchEnv, Policy


class RandomPolicy:
    """Actions uniform in [-1, 1]^7. Each episode's chunk at step t is drawn from a generator seeded by
    (episode seed, t), so batched and one-episode rollouts see the same actions."""

    name, image_size, wrist, uses_images = "random", None, False, False

    def __init__(self, replan: int = 5, horizon: int | None = None):
        self.replan = int(replan)
        self.horizon = int(horizon or replan)

    def reset(self, seeds: np.ndarray) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:  # -> (L, H, 7)
        return np.stack([np.random.default_rng([int(s), int(t)]).uniform(-1, 1, (self.horizon, ACTION_DIM))
                         for s, t in zip(obs["seed"], obs["t"], strict=True)]).astype(np.float32).reshape(
                             len(obs["seed"]), self.horizon, ACTION_DIM)


_LOADED: dict[tuple, Policy] = {}  # (run directory, device, replan, precision) -> its policy, loaded once per process


def policy_needs(spec: str, device: str = "cpu", replan: int | None = None,
                 precision: str = "fp32") -> tuple[int | None, bool]:
    """(image_size, wrist) the environment must render for policy `spec`."""
    if spec in ("expert", "random"):
        return None, False
    policy = load_run(spec, device, replan, precision)
    return policy.image_size, bool(policy.wrist)


def load_run(run: str, device: str = "cpu", replan: int | None = None, precision: str = "fp32") -> Policy:
    """A trained policy from its run directory (`predroute.policies.load_policy`, imported lazily);
    `replan` (--replan) is handed to it, else it keeps its own default."""
    key = (run, device, replan, precision)
    if key not in _LOADED:
        if not Path(run).is_dir():
            raise UserError(f"RUN {run}: not a directory (expected a trained policy's run directory, or "
                            "--policy expert|random)")
        try:
            from predroute.policies import load_policy
        except ImportError as err:
            raise UserError(f"RUN {run}: this install has no learned-policy loader ({err})") from None
        _LOADED[key] = load_policy(run, device=device, precision=precision,
                                   **({} if replan is None else {"replan": int(replan)}))
    return _LOADED[key]


def open_policy(spec: str, backend: Backend, env: BatchEnv, device: str = "cpu", replan: int | None = None,
                precision: str = "fp32") -> Policy:
    """The policy of `spec` ("expert", "random" or a run directory) for the episodes of `env`."""
    if spec == "expert":
        return backend.expert(env)
    if spec == "random":
        return RandomPolicy()
    return load_run(spec, device, replan, precision)
