"""Benchmark: the frozen-probe suite (5 probes x 5 partitions) for one encoder at the cpu scale, and
the torch closed-form ridge against scikit-learn's Ridge on the same data (Appendix B.3).

Synthetic features of the paper's shapes (a bank of 2,000 clips, 64 tokens, D=96, the cpu width)
over 50 validation episodes of 10 tasks; targets come from synthetic ground truth. One thread.

    python benchmarks/probes.py [--clips 2000] [--dim 96] [--repeats 3]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from sklearn.linear_model import Ridge  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from predroute.data.clips import spatial_split  # noqa: E402
from predroute.data.schema import Episode, GroundTruth  # noqa: E402
from predroute.diagnostics.probes import (  # noqa: E402
    RIDGE_ALPHA,
    ProbeConfig,
    episode_partitions,
    probe_design,
    probe_features,
    probe_targets,
    ridge_fit,
)

torch.set_num_threads(1)


def synthetic_episodes(n_episodes: int = 50, n_tasks: int = 10, T: int = 64, size: int = 128, k: int = 4,
                       seed: int = 0) -> list[Episode]:
    """Episodes with random object tracks and actions; frames are a zero view (no memory)."""
    rng = np.random.default_rng(seed)
    names = [f"object{i}" for i in range(10)]
    episodes = []
    for i in range(n_episodes):
        start = rng.uniform(10, size - 10, size=(1, k, 2))
        velocity = rng.normal(scale=0.6, size=(1, k, 2)) * (rng.random((1, k, 1)) < 0.5)
        centers = np.clip(start + velocity * np.arange(T)[:, None, None], 0, size - 1).astype(np.float32)
        gt = GroundTruth(object_centers_px=centers, object_names=list(rng.permutation(names)[:k]),
                         target_index=int(rng.integers(k)), eef_px=np.zeros((T, 2), np.float32))
        frames = np.broadcast_to(np.zeros((1, size, size, 3), np.uint8), (T, size, size, 3))
        episodes.append(Episode(agentview=frames, actions=rng.uniform(-1, 1, (T, 7)).astype(np.float32),
                                instruction="", task_id=i % n_tasks, suite="object", gt=gt))
    return episodes


def bank_of(episodes: list[Episode], n_clips: int, horizon: int, seed: int = 0) -> np.ndarray:
    starts = np.array([(e, t) for e, ep in enumerate(episodes) for t in range(len(ep) - horizon)], np.int64)
    pick = np.random.default_rng(seed).choice(len(starts), size=min(n_clips, len(starts)), replace=False)
    return starts[np.sort(pick)]


def best_of(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def ridge_row(label: str, X: torch.Tensor, Y: torch.Tensor, alpha: float, repeats: int) -> str:
    """Time torch ridge (auto form) and sklearn Ridge on one design; compare coefficients."""
    Xn, Yn = X.numpy(), Y.numpy()
    t_torch, (W, b) = best_of(lambda: ridge_fit(X, Y, alpha), repeats)
    with threadpool_limits(1):
        t_sk, ref = best_of(lambda: Ridge(alpha=alpha, fit_intercept=True).fit(Xn, Yn), repeats)
    err = max(np.abs(W.numpy() - ref.coef_.T).max(), np.abs(b.numpy() - ref.intercept_).max())
    form = "dual" if X.shape[0] < X.shape[1] else "primal"
    return (f"{label:<14s} {X.shape[0]:>7d} x {X.shape[1]:<5d} {form:<6s} {t_torch * 1e3:>10.1f} "
            f"{t_sk * 1e3:>12.1f} {t_sk / t_torch:>8.2f}x {err:>10.2e} {'yes' if err < 1e-5 else 'NO'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=2000)
    parser.add_argument("--dim", type=int, default=96)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    config = ProbeConfig(n_clips=args.clips)
    episodes = synthetic_episodes()
    starts = bank_of(episodes, args.clips, config.horizon)
    near = spatial_split(episodes)
    feats = torch.randn(len(starts), 64, args.dim, generator=torch.Generator().manual_seed(0))
    print(f"threads: torch {torch.get_num_threads()}, BLAS 1 (OMP/OPENBLAS/MKL_NUM_THREADS=1)")
    print(f"bank: {len(starts)} clips x 64 tokens x D={args.dim}, {len(episodes)} episodes, 10 tasks\n")

    t_suite, out = best_of(lambda: probe_features({"visual": feats}, episodes, starts, near, config), 1)
    fits = sum(len(v["partitions"]) for v in out["streams"]["visual"].values())
    print(f"probe suite (5 probes x {out['n_partitions']} partitions = {fits} ridge fits, one stream): "
          f"{t_suite:.2f} s")

    tg = probe_targets(episodes, starts, config.horizon)
    held = episode_partitions(episodes, np.unique(starts[:, 0]), config.n_partitions, seed=config.seed)[0]
    print(f"\n{'probe':<14s} {'fit design':>15s} {'form':<6s} {'torch ms':>10s} {'sklearn ms':>12s} "
          f"{'speedup':>9s} {'max |dW|':>10s} {'<1e-5':>5s}")
    for name in ("position", "identity", "displacement", "action", "geometry"):
        X, Y, clip = probe_design(name, feats.double(), tg)
        fit = torch.from_numpy(~np.isin(starts[clip, 0], held) & near[starts[clip, 0]])
        print(ridge_row(name, X[fit], Y[fit].double(), RIDGE_ALPHA[name], args.repeats))


if __name__ == "__main__":
    main()
