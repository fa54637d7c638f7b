"""Frozen ridge probes of a token grid (Appendix B.3, Table B.3, Figure 2d).

A frozen encoder is read on a bank of 2,000 validation clips; five task-stratified episode
partitions each hold out about a quarter of each task's episodes. Every probe is a closed-form ridge
fitted on the near-center clips of the partition's training episodes and evaluated on the
near-center and the spatial-tail clips of its held-out episodes; results average over partitions.

Probes (ridge strength in brackets):
- position (10): the grid average-pooled to 4x4 -> the current object centers;
- identity (10): the token at the target object's patch -> its identity, ridge on one-hot, accuracy;
- displacement (1): for each visible object that moves more than a quarter patch over h, its current
  patch token -> its displacement at t + h;
- action (10): the pooled grid -> the next h actions;
- geometry (1): at every token, the vector from the token's center to each object center.

Conventions, chosen where the paper leaves room:
- pixel targets are divided by the image height/width, so R^2 is comparable across resolutions;
- R^2 pools squared errors over all outputs of a probe: 1 - sum (y - y_hat)^2 / sum (y - mean_train)^2,
  with the mean of the *training* rows (the paper's "relative to the training-set mean"), so a probe
  that predicts the training mean scores 0 and a shift between splits can make R^2 negative;
- the position and geometry probes read the first K objects, K the smallest object count in the bank.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from tqdm.auto import tqdm

from predroute.data.schema import Episode
from predroute.errors import GroundTruthUnavailable, UserError

PROBES = ("position", "identity", "displacement", "action", "geometry")
RIDGE_ALPHA = {"position": 10.0, "identity": 10.0, "displacement": 1.0, "action": 10.0, "geometry": 1.0}


@dataclass(frozen=True)
class ProbeConfig:
    n_clips: int = 2000  # size of the clip bank drawn from the validation episodes
    n_partitions: int = 5  # task-stratified episode partitions
    held_out_fraction: float = 0.25  # share of each task's episodes that a partition holds out
    horizon: int = 24  # h: future-displacement horizon and action-chunk length
    pooled_grid: int = 4  # position and action probes read the grid average-pooled to this side
    seed: int = 0  # draws the bank and the partitions
    batch_size: int = 64  # feature-extraction batch


# ----------------------------------------------------------------------------- ridge and R^2


def ridge_fit(X, Y, alpha: float, form: str = "auto") -> tuple[Tensor, Tensor]:
    """Closed-form ridge with an unpenalised intercept (centering), in float64.

    X: (n, d), Y: (n, k) or (n,). Returns W (d, k) and b (k,) with Y ~ X @ W + b, the same solution as
    scikit-learn's `Ridge(alpha, fit_intercept=True)`. Uses the dual form
    W = Xc^T (Xc Xc^T + alpha I)^-1 Yc when n < d (an n x n system) and the primal form
    W = (Xc^T Xc + alpha I)^-1 Xc^T Yc otherwise (Xc, Yc centered).
    form: "auto" | "dual" | "primal" (forcing one is for tests and benchmarks; both give the same W).
    """
    if alpha <= 0:
        raise ValueError(f"ridge alpha must be > 0, got {alpha}")
    X, Y = _f64(X), _f64(Y)
    Y = Y[:, None] if Y.ndim == 1 else Y
    x_mean, y_mean = X.mean(0), Y.mean(0)
    Xc, Yc = X - x_mean, Y - y_mean
    n, d = Xc.shape
    if form not in ("auto", "dual", "primal"):
        raise ValueError(f"ridge form must be auto, dual or primal, got {form!r}")
    if form == "dual" or (form == "auto" and n < d):
        gram = Xc @ Xc.T
        gram.diagonal().add_(alpha)
        W = Xc.T @ torch.cholesky_solve(Yc, torch.linalg.cholesky(gram))
    else:
        cov = Xc.T @ Xc
        cov.diagonal().add_(alpha)
        W = torch.cholesky_solve(Xc.T @ Yc, torch.linalg.cholesky(cov))
    return W, y_mean - x_mean @ W


def ridge_predict(X, W: Tensor, b: Tensor) -> Tensor:
    """X: (n, d) -> (n, k)."""
    return _f64(X) @ W + b


def _f64(x) -> Tensor:
    return x.to(torch.float64) if isinstance(x, Tensor) else torch.from_numpy(np.array(x, dtype=np.float64))


def r2_score(y_true, y_pred, train_mean) -> float:
    """R^2 relative to the training-set mean (Appendix B.3), pooled over outputs.

    y_true, y_pred: (n, k); train_mean: (k,) the mean of the rows the probe was fitted on.
    """
    y_true = _f64(y_true)
    y_pred = _f64(y_pred).reshape(y_true.shape)
    train_mean = _f64(train_mean).reshape(-1)
    sse = ((y_true - y_pred) ** 2).sum()
    sst = ((y_true.reshape(len(y_true), -1) - train_mean) ** 2).sum()
    return float("nan") if len(y_true) == 0 or sst == 0 else float(1.0 - sse / sst)


# ----------------------------------------------------------------------------- features


def gather_frames(episodes: Sequence[Episode], starts: np.ndarray, offset: int = 0) -> np.ndarray:
    """starts: (n, 2) [episode_index, t] -> main-camera frames at t + offset, uint8 (n, H, W, 3)."""
    return np.stack([episodes[int(e)].agentview[int(t) + offset] for e, t in starts])


@contextlib.contextmanager
def eval_mode(encoder):
    was_training = bool(getattr(encoder, "training", False))
    if isinstance(encoder, torch.nn.Module):
        encoder.eval()
    try:
        yield
    finally:
        if isinstance(encoder, torch.nn.Module):
            encoder.train(was_training)


def _cpu(out):
    if isinstance(out, dict):
        return {k: None if v is None else _cpu(v) for k, v in out.items()}
    return out.detach().to("cpu", torch.float32)


def _cat(outs: list):
    if isinstance(outs[0], dict):
        return {k: None if outs[0][k] is None else torch.cat([o[k] for o in outs]) for k in outs[0]}
    return torch.cat(outs)


def extract(fn: Callable, episodes: Sequence[Episode], starts: np.ndarray, offset: int = 0,
            batch_size: int = 64, desc: str | None = None, encoder=None):
    """Apply `fn` (e.g. `encoder.encode`) to the frames at t + offset of every clip, batched under
    torch.no_grad, the encoder (if given) in eval mode. Returns a float32 CPU tensor (n, ...) or a
    dict of them (None entries kept)."""
    outs = []
    with torch.no_grad(), eval_mode(encoder):
        for i in tqdm(range(0, len(starts), batch_size), desc=desc, disable=None, leave=False):
            outs.append(_cpu(fn(gather_frames(episodes, starts[i:i + batch_size], offset))))
    return _cat(outs)


def extract_streams(encoder, episodes: Sequence[Episode], starts: np.ndarray,
                    batch_size: int = 64) -> dict[str, Tensor]:
    """Encoder streams at the clips' current frames: {"visual": (n, N, D)[, "special": (n, M, D)]}."""
    out = extract(encoder.encode, episodes, starts, 0, batch_size, "encode", encoder)
    return {k: v for k, v in out.items() if k in ("visual", "special") and v is not None}


# ----------------------------------------------------------------------------- bank and partitions


def probe_bank(episodes: Sequence[Episode], episode_ids: Sequence[int], horizon: int = 24,
               n_clips: int = 2000, seed: int = 0) -> np.ndarray:
    """The clip bank: up to n_clips clip starts (n, 2) [episode_index, t] of `episode_ids`, drawn
    without replacement (seeded) and sorted; all of them when there are fewer."""
    from predroute.data.clips import clip_starts

    starts = np.asarray(clip_starts(episodes, horizon, episode_ids=list(episode_ids)), dtype=np.int64)
    if len(starts) > n_clips:
        pick = np.random.default_rng(seed).choice(len(starts), size=n_clips, replace=False)
        starts = starts[np.sort(pick)]
    return starts


def episode_partitions(episodes: Sequence[Episode], episode_ids: Sequence[int], n_partitions: int = 5,
                       held_out_fraction: float = 0.25, seed: int = 0) -> list[np.ndarray]:
    """Task-stratified episode partitions: for each, the held-out episode indices.

    The episodes are dealt round-robin over the tasks (each task's episodes and the task order
    shuffled once, seeded), and partition p holds out the K = max(1, round(fraction * n)) consecutive
    episodes of that deal starting at p * K (cyclically). A window of the deal takes every task in
    turn, so each partition holds out about a quarter of every task's episodes (exactly K / n_tasks
    per task when that divides), and the partitions rotate through all episodes like folds. Tasks
    with few episodes (even one) need no special case.
    """
    rng = np.random.default_rng(seed)
    by_task: dict[tuple, list[int]] = {}
    for i in sorted(int(i) for i in episode_ids):
        by_task.setdefault((episodes[i].suite, int(episodes[i].task_id)), []).append(i)
    tasks = [rng.permutation(by_task[key]).tolist() for key in sorted(by_task)]
    tasks = [tasks[j] for j in rng.permutation(len(tasks))]
    deal = [t[i] for i in range(max(map(len, tasks), default=0)) for t in tasks if i < len(t)]
    n = len(deal)
    k = max(1, int(round(held_out_fraction * n))) if n > 1 else 0
    held = [[deal[(p * k + j) % n] for j in range(k)] for p in range(n_partitions)]
    return [np.array(sorted(h), dtype=np.int64) for h in held]


# ----------------------------------------------------------------------------- targets


@dataclass
class ProbeTargets:
    """Ground truth of the bank's clips, pixel quantities divided by the image size."""

    centers: np.ndarray  # (n, K, 2) object centers at t, (row, col) / (H, W)
    displacement: np.ndarray  # (n, K, 2) center at t + h minus center at t, / (H, W)
    visible: np.ndarray  # (n, K) bool, visible at t (all True when the data has no visibility)
    target_center: np.ndarray  # (n, 2) the target object's center at t, / (H, W)
    identity: np.ndarray  # (n,) int64 class index of the target object's name
    classes: list  # class names, index -> name
    actions: np.ndarray  # (n, h * 7) the next h actions, flattened


def probe_targets(episodes: Sequence[Episode], starts: np.ndarray, horizon: int = 24) -> ProbeTargets:
    """Read the probes' targets from each clip's episode ground truth."""
    for e in np.unique(starts[:, 0]):
        if episodes[int(e)].gt is None:
            raise GroundTruthUnavailable(f"episode {int(e)} has no gt/ group: the probes need object centers")
    k = min(episodes[int(e)].gt.object_centers_px.shape[1] for e in np.unique(starts[:, 0]))
    rows = [_clip_targets(episodes[int(e)], int(t), horizon, k) for e, t in starts]
    names = [str(r["name"]) for r in rows]
    classes = sorted(set(names))
    return ProbeTargets(
        centers=np.stack([r["centers"] for r in rows]),
        displacement=np.stack([r["displacement"] for r in rows]),
        visible=np.stack([r["visible"] for r in rows]),
        target_center=np.stack([r["target"] for r in rows]),
        identity=np.array([classes.index(n) for n in names], dtype=np.int64),
        classes=classes,
        actions=np.stack([r["actions"] for r in rows]),
    )


def _clip_targets(ep: Episode, t: int, horizon: int, k: int) -> dict:
    gt = ep.gt
    size = np.array(ep.image_size, dtype=np.float64)
    centers = gt.object_centers_px[t, :k].astype(np.float64) / size
    future = gt.object_centers_px[t + horizon, :k].astype(np.float64) / size
    visible = np.ones(k, bool) if gt.visible is None else gt.visible[t, :k].astype(bool)
    chunk = ep.actions[t:t + horizon].astype(np.float64)
    if len(chunk) < horizon:
        raise UserError(f"episode of length {len(ep)}: clip t={t} has fewer than {horizon} next actions")
    return dict(centers=centers, displacement=future - centers, visible=visible,
                target=gt.object_centers_px[t, gt.target_index].astype(np.float64) / size,
                name=gt.object_names[gt.target_index], actions=chunk.reshape(-1))


# ----------------------------------------------------------------------------- probe designs


def grid_side(n_tokens: int) -> int:
    g = int(round(n_tokens ** 0.5))
    if g * g != n_tokens:
        raise UserError(f"probes need a square token grid, got {n_tokens} tokens")
    return g


def token_at(points: np.ndarray, g: int) -> np.ndarray:
    """points: (..., 2) (row, col) / (H, W) in [0, 1] -> row-major index of the g x g patch holding it."""
    rc = np.clip(np.floor(points * g), 0, g - 1).astype(np.int64)
    return rc[..., 0] * g + rc[..., 1]


def token_centers(g: int) -> np.ndarray:
    """(g*g, 2) centers of the grid's patches, (row, col) / (H, W), row-major."""
    c = (np.arange(g) + 0.5) / g
    return np.stack(np.meshgrid(c, c, indexing="ij"), -1).reshape(-1, 2)


def pooled(features: Tensor, side: int) -> Tensor:
    """features: (n, N, D) row-major grid -> (n, side*side*D) the grid average-pooled to side x side."""
    n, N, D = features.shape
    g = grid_side(N)
    x = features.transpose(1, 2).reshape(n, D, g, g)
    return F.adaptive_avg_pool2d(x, side).flatten(1)


def probe_design(name: str, features: Tensor, tg: ProbeTargets, pooled_side: int = 4,
                 patch_grid: int | None = None):
    """One probe's regression: (X (m, d), Y (m, k), clip (m,) the bank row of each sample).

    features: (n, N, D) one stream of the bank. Identity's Y is one-hot over `tg.classes`.
    patch_grid: the side of the grid whose quarter patch defines a moving object (default this
    stream's; the suite passes the visual grid so that every stream probes the same objects).
    """
    n, N, _ = features.shape
    g = grid_side(N)
    rows = np.arange(n)
    if name in ("position", "action"):
        y = tg.centers.reshape(n, -1) if name == "position" else tg.actions
        return pooled(features, pooled_side), torch.from_numpy(y), rows
    if name == "identity":
        x = features[rows, token_at(tg.target_center, g)]
        return x, F.one_hot(torch.from_numpy(tg.identity), len(tg.classes)).double(), rows
    if name == "displacement":
        quarter_patch = 0.25 / (patch_grid or g)  # in image-size units
        moving = tg.visible & (np.linalg.norm(tg.displacement, axis=-1) > quarter_patch)
        clip, obj = np.nonzero(moving)
        x = features[clip, token_at(tg.centers[clip, obj], g)]
        return x, torch.from_numpy(tg.displacement[clip, obj]), clip
    if name == "geometry":
        vec = tg.centers[:, None, :, :] - token_centers(g)[None, :, None, :]  # (n, N, K, 2)
        return features.reshape(n * N, -1), torch.from_numpy(vec.reshape(n * N, -1)), np.repeat(rows, N)
    raise UserError(f"unknown probe {name!r}; expected one of {PROBES}")


# ----------------------------------------------------------------------------- the suite


def _score(name: str, X: Tensor, Y: Tensor, fit: np.ndarray, evals: dict[str, np.ndarray]) -> dict:
    """Fit one probe on rows `fit`, score it on each named row set (R^2, or accuracy for identity)."""
    out = {"n_fit": int(fit.sum()), **{f"n_{k}": int(v.sum()) for k, v in evals.items()}}
    if fit.sum() < 2:
        return {**out, **{k: float("nan") for k in evals}}
    fit = torch.from_numpy(fit)
    W, b = ridge_fit(X[fit], Y[fit], RIDGE_ALPHA[name])
    for split, rows in evals.items():
        rows = torch.from_numpy(rows)
        if not rows.any():
            out[split] = float("nan")
        elif name == "identity":
            pred = ridge_predict(X[rows], W, b).argmax(1)
            out[split] = float((pred == Y[rows].argmax(1)).double().mean())
        else:
            out[split] = r2_score(Y[rows], ridge_predict(X[rows], W, b), Y[fit].mean(0))
    return out


def _nanmean(values) -> float:
    """Mean over the partitions that had clips of the split (NaN when none had)."""
    x = np.asarray(values, dtype=np.float64)
    return float(x[np.isfinite(x)].mean()) if np.isfinite(x).any() else float("nan")


def probe_features(features: dict[str, Tensor], episodes: Sequence[Episode], starts: np.ndarray,
                   near_center: np.ndarray, config: ProbeConfig = ProbeConfig(),
                   probes: Sequence[str] = PROBES) -> dict:
    """The probe suite on precomputed bank features {stream: (n, N, D)}; see `run_probes`."""
    tg = probe_targets(episodes, starts, config.horizon)
    near_center = np.asarray(near_center, dtype=bool)
    partitions = episode_partitions(episodes, np.unique(starts[:, 0]), config.n_partitions,
                                    config.held_out_fraction, config.seed)
    visual_grid = grid_side(features["visual"].shape[1]) if "visual" in features else None
    results: dict = {}
    bar = tqdm(total=len(features) * len(probes) * len(partitions), desc="probes", disable=None)
    for stream, feats in features.items():
        results[stream] = {}
        feats = feats.to(torch.float64)
        for name in probes:
            X, Y, clip = probe_design(name, feats, tg, config.pooled_grid, visual_grid)
            ep = starts[clip, 0]
            near = near_center[ep]
            per_partition = []
            for held in partitions:
                is_held = np.isin(ep, held)
                per_partition.append(_score(name, X, Y, ~is_held & near,
                                            {"near": is_held & near, "tail": is_held & ~near}))
                bar.update(1)
            results[stream][name] = {
                "metric": "accuracy" if name == "identity" else "r2",
                "near": _nanmean([p["near"] for p in per_partition]),
                "tail": _nanmean([p["tail"] for p in per_partition]),
                "partitions": per_partition,
            }
    bar.close()
    return {"streams": results, "n_clips": int(len(starts)), "n_partitions": len(partitions),
            "classes": tg.classes, "config": asdict(config)}


def run_probes(encoder, episodes: Sequence[Episode], episode_ids: Sequence[int] | None = None,
               near_center: np.ndarray | None = None, config: ProbeConfig = ProbeConfig(),
               probes: Sequence[str] = PROBES) -> dict:
    """Frozen ridge probes of `encoder` (Appendix B.3).

    encoder: any object with `encode(images) -> dict(visual=(B, N, D), special=(B, M, D) | None)`;
    every stream it returns is probed (the special-token stream in patch order).
    episode_ids: the episodes the bank is drawn from (default: the validation episodes of
    `episode_split`); near_center: (n_episodes,) bool (default: `spatial_split(episodes)`).
    Returns {"streams": {stream: {probe: {"metric", "near", "tail", "partitions": [...]}}},
    "n_clips", "n_partitions", "classes", "config"}; near/tail average over partitions.
    """
    from predroute.data import clips

    if episode_ids is None:
        episode_ids = clips.episode_split(len(episodes))[1]
    if near_center is None:
        near_center = clips.spatial_split(episodes)
    starts = probe_bank(episodes, episode_ids, config.horizon, config.n_clips, config.seed)
    if len(starts) == 0:
        raise UserError(f"no clip of horizon {config.horizon} in the {len(episode_ids)} probe episodes")
    features = extract_streams(encoder, episodes, starts, config.batch_size)
    return probe_features(features, episodes, starts, near_center, config, probes)
