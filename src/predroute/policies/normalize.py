"""Action and state normalization from training statistics (openpi's norm stats; Appendix D.1).

As pi0.5 does, each dimension is mapped by its 1st and 99th training percentiles to [-1, 1]:
x_n = 2 (x - q01) / (q99 - q01 + eps) - 1. A dimension that never varies (the tabletop's rotation
actions are always 0) maps to a constant and back exactly. The statistics are computed once on the
training episodes and saved as `norm_stats.json` in the run directory, so evaluation applies the
training transform.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from predroute.errors import UserError
from predroute.io import atomic_json
from predroute.policies.config import BODIES, BODY_SCALE

FILE = "norm_stats.json"
EPS = 1e-6


def quantile_stats(x: np.ndarray) -> dict:
    """(n, d) samples -> {"q01": (d,), "q99": (d,), "mean": (d,), "std": (d,)} lists."""
    x = np.asarray(x, np.float64)
    return {"q01": np.quantile(x, 0.01, axis=0).tolist(), "q99": np.quantile(x, 0.99, axis=0).tolist(),
            "mean": x.mean(0).tolist(), "std": x.std(0).tolist()}


class Normalizer:
    """q01/q99 normalization of one quantity (actions or state), numpy in and out, float32."""

    def __init__(self, q01, q99):
        self.q01 = np.asarray(q01, np.float32)
        self.scale = np.asarray(q99, np.float32) - self.q01 + EPS

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return (2.0 * (np.asarray(x, np.float32) - self.q01) / self.scale - 1.0).astype(np.float32)

    def inverse(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, np.float32) + 1.0) * 0.5 * self.scale + self.q01).astype(np.float32)


def compute_norm_stats(episodes) -> dict:
    """{"actions": ..., "state": ...} over every frame of the training episodes."""
    missing = [i for i, ep in enumerate(episodes) if ep.state is None]
    if missing:
        raise UserError(f"policy data: episode {missing[0]} has no obs state (the policy needs proprioception)")
    return {"actions": quantile_stats(np.concatenate([ep.actions for ep in episodes])),
            "state": quantile_stats(np.concatenate([ep.state for ep in episodes]))}


def save_norm_stats(stats: dict, run_dir: str | Path) -> None:
    atomic_json(Path(run_dir) / FILE, stats, indent=1)


def load_norm_stats(run_dir: str | Path) -> dict:
    path = Path(run_dir) / FILE
    try:
        stats = json.loads(path.read_text())
        for key in ("actions", "state"):
            Normalizer(stats[key]["q01"], stats[key]["q99"])
        return stats
    except FileNotFoundError:
        raise UserError(f"{path}: missing (expected a policy run directory)") from None
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise UserError(f"{path}: not a norm-stats file ({err})") from None


def normalizers(stats: dict) -> tuple[Normalizer, Normalizer]:
    """(actions, state) normalizers of saved statistics."""
    return (Normalizer(stats["actions"]["q01"], stats["actions"]["q99"]),
            Normalizer(stats["state"]["q01"], stats["state"]["q99"]))


def with_history(now: np.ndarray, before: np.ndarray) -> np.ndarray:
    """The state token's input of a policy with `state_history` k: the normalized state now and its
    change since k steps before, (..., 2 * state_dim). At an episode's start `before` is `now` itself,
    so the change is 0; training clamps t - k at the episode's first step the same way."""
    now, before = np.asarray(now, np.float32), np.asarray(before, np.float32)
    return np.concatenate([now, now - before], axis=-1)


def body_features(centers: np.ndarray, eef: np.ndarray) -> np.ndarray:
    """The `privileged` state's extra inputs: (..., K, 3) body centres and (..., 3) grip points (metres)
    -> (..., BODIES * 4) float32, for each body its centre minus the grip point over BODY_SCALE and a
    presence flag 1; rows past K are zero (tasks have up to BODIES bodies). The MLP of
    `benchmarks/policy_privileged.py` reads the same features. The arithmetic is in the inputs' own
    precision (float32 ground truth, float64 simulator state); the result is rounded to float32."""
    centers, eef = np.asarray(centers), np.asarray(eef)
    k = centers.shape[-2]
    if centers.shape[-1] != 3 or eef.shape[-1] != 3 or centers.shape[:-2] != eef.shape[:-1]:
        raise UserError(f"body_features: expected (..., K, 3) centres and (..., 3) grip points, "
                        f"got {centers.shape} and {eef.shape}")
    if k > BODIES:
        raise UserError(f"body_features: {k} bodies, more than the {BODIES} the privileged state holds")
    out = np.zeros((*eef.shape[:-1], BODIES, 4), np.float32)
    out[..., :k, :3] = (centers - eef[..., None, :]) / BODY_SCALE
    out[..., :k, 3] = 1.0
    return out.reshape(*eef.shape[:-1], BODIES * 4)
