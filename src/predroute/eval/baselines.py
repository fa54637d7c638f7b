"""The policies every evaluation can measure beside a trained one: the scripted expert (the ceiling,
from the backend), the expert planning from wrong positions (`expert:METRES`, `expert:blind`: what a
policy's localization must achieve), a uniform-random policy (the floor), and `open_policy`, which
resolves `--policy expert|expert:ERROR|random` or a run directory (Section 6; issues 13 and 14)."""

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


def scripted(spec: str) -> tuple[str, float | str | None] | None:
    """("expert", belief) or ("random", None) for a scripted policy's spec, None for a run directory;
    UserError for a malformed belief (`expert:0.01` metres, `expert:blind`)."""
    if spec == "random":
        return "random", None
    if spec == "expert":
        return "expert", None
    if not spec.startswith("expert:"):
        return None
    value = spec.split(":", 1)[1]
    if value == "blind":
        return "expert", "blind"
    try:
        error = float(value)
    except ValueError:
        error = -1.0
    if not 0 <= error < 1:
        raise UserError(f"--policy {spec}: expected expert:METRES (a belief error in metres, 0 <= e < 1, "
                        "e.g. expert:0.01) or expert:blind")
    return "expert", error


_LOADED: dict[tuple, Policy] = {}  # (run directory, device, replan, precision) -> its policy, loaded once per process


def policy_needs(spec: str, device: str = "cpu", replan: int | None = None,
                 precision: str = "fp32") -> tuple[int | None, bool]:
    """(image_size, wrist) the environment must render for policy `spec`."""
    if scripted(spec):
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
    """The policy of `spec` ("expert", "expert:ERROR", "random" or a run directory) for `env`'s episodes."""
    kind = scripted(spec)
    if kind and kind[0] == "expert":
        return backend.expert(env) if kind[1] is None else backend.expert(env, kind[1])
    if kind:
        return RandomPolicy()
    return load_run(spec, device, replan, precision)
