"""Decoded-forecast evaluation (Appendix B.2, eq. B.1-B.2, Table B.2, Figure 2a-c).

A small conv pixel decoder D is fitted on frozen *real-frame* target features only (the decoder is
trained on `z.detach()`, so its loss never reaches the encoder, and forecast features never enter its
training). It then decodes the copy D(z_t), the prediction D(z_t + r_hat_t) and the oracle
D(z_{t+h}), all scored against the true future frame o_{t+h} in [0, 1].

Conventions, chosen where the paper leaves room (each is stated in the output's `conventions`):
- Gap closure G = (MSE_copy - MSE_pred) / (MSE_copy - MSE_oracle) uses the MSEs *pooled over the
  split* (eq. B.2 is written with MSEs, not with an average of per-sample ratios, which a sample
  whose copy is almost as good as its oracle would dominate). All pixels: the mean over every pixel
  and channel of the split. Moving pixels: squared errors pooled over the moving pixels of the
  split's retained samples. Per-sample G is computed only to choose the figure's examples.
- Moving pixel: mean absolute RGB change |o_{t+h} - o_t| above 0.08; a sample with at most 20
  moving pixels is left out of the moving-pixel results (and only of those).
- Change magnitude: spatial mean of the per-pixel RGB L2 norm of the change. Decoded- and
  oracle-change slopes are ordinary least-squares slopes *with an intercept* of decoded vs actual
  magnitude across samples (an intercept absorbs the decoder's change floor; the intercept is
  reported too).
- Change-map correlation: per-sample Pearson correlation over pixels between the decoded change map
  |D(z_t + r_hat) - D(z_t)| and the actual one |o_{t+h} - o_t|; a split reports its median
  (`aggregate_seeds` gives the pooled median over seeds and the range of per-seed medians).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm.auto import tqdm

from predroute.data.schema import Episode
from predroute.diagnostics.probes import extract, gather_frames, grid_side
from predroute.errors import UserError
from predroute.io import save_figure
from predroute.stats.aggregate import seed_cell


@dataclass(frozen=True)
class DecoderConfig:
    steps: int = 12_000  # Adam steps of the decoder fit
    batch_size: int = 48  # decoder training batch
    lr: float = 1.5e-3  # peak learning rate, cosine-decayed to 0
    mse_weight: float = 0.5  # loss = l1 + mse_weight * MSE (+ edge_weight * edge term)
    edge_weight: float = 0.0  # l1 on horizontal and vertical finite differences (0: the paper's loss)
    channels: tuple[int, ...] = (256, 128, 64, 32)  # conv widths of the upsampling stages
    n_fit_episodes: int = 35  # held-out episodes whose real frames fit the decoder
    n_eval_episodes: int = 15  # disjoint episodes the forecasts are evaluated on
    max_fit_frames: int = 8192  # real frames of the fit episodes encoded for training (seeded draw)
    max_eval_clips: int = 640  # evaluation clips (seeded draw; the paper has 617 per seed)
    horizon: int = 24  # h
    moving_threshold: float = 0.08  # mean absolute RGB change that makes a pixel moving
    min_moving_pixels: int = 20  # samples with at most this many moving pixels are excluded
    batch_size_eval: int = 32  # encoding and decoding batch
    seed: int = 0  # episode split, frame and clip draws, decoder init and batches


PRESETS = {
    "paper": DecoderConfig(),
    # cpu: 6,400 steps of batch 8 (docs/results/decoder_calibration, session 26): the same 51,200
    # samples as 1,600 of batch 32, and more updates is what the underfit decoder needed: gripper-window
    # R^2 0.59 / 0.61 (vision / special) against 0.25 / 0.13 with 800 of 32, in about 325 CPU s a fit
    "cpu": DecoderConfig(steps=6400, batch_size=8, channels=(96, 64, 32, 16), max_fit_frames=2048,
                         max_eval_clips=256),
    "smoke": DecoderConfig(steps=8, batch_size=8, channels=(16, 8), max_fit_frames=32, max_eval_clips=12),
}


def get_decoder_preset(name: str) -> DecoderConfig:
    if name not in PRESETS:
        raise UserError(f"decoder preset {name!r} is unknown; expected one of {sorted(PRESETS)}")
    return PRESETS[name]


class PixelDecoder(nn.Module):
    """Token grid (B, N, Dt) -> image (B, 3, H, W) in [0, 1]: a 1x1 projection, then stages of x2
    nearest upsampling + 3x3 conv + GroupNorm + GELU until the grid reaches the image size."""

    def __init__(self, in_dim: int, n_tokens: int, image_hw: tuple[int, int], channels: Sequence[int]):
        super().__init__()
        self.grid, self.image_hw = grid_side(n_tokens), tuple(int(s) for s in image_hw)
        stages = max(0, math.ceil(math.log2(max(self.image_hw) / self.grid)))
        widths = [channels[min(i, len(channels) - 1)] for i in range(stages + 1)]
        self.inp = nn.Conv2d(in_dim, widths[0], 1)
        self.ups = nn.ModuleList(
            nn.Sequential(nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(c_in, c_out, 3, padding=1),
                          nn.GroupNorm(1, c_out), nn.GELU())
            for c_in, c_out in zip(widths[:-1], widths[1:], strict=True))
        self.out = nn.Conv2d(widths[-1], 3, 3, padding=1)

    def forward(self, z: Tensor) -> Tensor:  # z: (B, N, Dt) -> (B, 3, H, W)
        B, N, D = z.shape
        x = self.inp(z.transpose(1, 2).reshape(B, D, self.grid, self.grid))
        for up in self.ups:
            x = up(x)
        x = torch.sigmoid(self.out(x))
        return x if x.shape[-2:] == self.image_hw else F.interpolate(x, self.image_hw, mode="area")


def to_float_images(frames) -> Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, H, W) in [0, 1]."""
    return torch.as_tensor(np.asarray(frames)).permute(0, 3, 1, 2).float() / 255.0


def image_gradients(x: Tensor) -> tuple[Tensor, Tensor]:
    """(B, C, H, W) -> forward differences along rows (B, C, H-1, W) and columns (B, C, H, W-1)."""
    return x[..., 1:, :] - x[..., :-1, :], x[..., :, 1:] - x[..., :, :-1]


def decoder_loss(pred: Tensor, target: Tensor, mse_weight: float = 0.5, edge_weight: float = 0.0) -> Tensor:
    """l1 + 0.5 MSE (Table B.2), plus optionally edge_weight x the l1 distance of the images'
    finite differences (an edge term: blurring a small object away costs more than under l1 alone,
    a constant offset costs nothing extra). The calibration is in benchmarks/decoder_calibration.py."""
    loss = F.l1_loss(pred, target) + mse_weight * F.mse_loss(pred, target)
    if edge_weight:
        loss = loss + edge_weight * sum(F.l1_loss(p, t) for p, t in zip(image_gradients(pred),
                                                                        image_gradients(target), strict=True))
    return loss


def fit_decoder(features: Tensor, frames: np.ndarray, config: DecoderConfig = DecoderConfig(),
                device: str | None = None) -> PixelDecoder:
    """Fit D on real-frame target features (n, N, Dt) and their frames uint8 (n, H, W, 3).

    Adam with a cosine-decayed learning rate; the features are detached so nothing reaches the
    encoder. device: where D trains (default cuda when available, else cpu).
    """
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    features = features.detach().float().to(device)
    with torch.random.fork_rng(devices=[]):  # seeded init without touching the global generator
        torch.manual_seed(config.seed)
        dec = PixelDecoder(features.shape[2], features.shape[1], frames.shape[1:3], config.channels).to(device)
    opt = torch.optim.Adam(dec.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.5 * (1.0 + math.cos(math.pi * min(s, config.steps) / config.steps)))
    gen = torch.Generator().manual_seed(config.seed)
    for _ in tqdm(range(config.steps), desc="decoder", disable=None, leave=False):
        idx = torch.randint(len(features), (min(config.batch_size, len(features)),), generator=gen)
        target = to_float_images(frames[idx.numpy()]).to(device)
        loss = decoder_loss(dec(features[idx.to(device)]), target, config.mse_weight, config.edge_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    return dec.eval()


def decoder_episodes(episode_ids: Sequence[int], config: DecoderConfig = DecoderConfig()):
    """(fit_ids, eval_ids): a seeded, disjoint split of the held-out episodes, 35 to fit and 15 to
    evaluate when there are 50 (the same 7:3 proportion when there are fewer)."""
    ids = np.random.default_rng(config.seed).permutation(np.asarray(episode_ids, dtype=np.int64))
    if len(ids) < 2:
        raise UserError(f"the decoder needs at least 2 held-out episodes, got {len(ids)}")
    total = config.n_fit_episodes + config.n_eval_episodes
    n_fit = config.n_fit_episodes if len(ids) >= total else int(round(len(ids) * config.n_fit_episodes / total))
    n_fit = min(max(n_fit, 1), len(ids) - 1)
    n_eval = min(config.n_eval_episodes, len(ids) - n_fit)
    return np.sort(ids[:n_fit]), np.sort(ids[n_fit:n_fit + n_eval])


def _draw(rows: np.ndarray, n: int, seed: int) -> np.ndarray:
    if len(rows) <= n:
        return rows
    return rows[np.sort(np.random.default_rng(seed).choice(len(rows), size=n, replace=False))]


def fit_decoder_for(encoder, episodes: Sequence[Episode], fit_ids: Sequence[int],
                    config: DecoderConfig = DecoderConfig(), device: str | None = None) -> PixelDecoder:
    """Encode real frames of the fit episodes with `encoder.target_features` and fit D on them."""
    frames_at = np.concatenate([np.stack([np.full(len(episodes[i]), i), np.arange(len(episodes[i]))], 1)
                                for i in fit_ids]).astype(np.int64)
    frames_at = _draw(frames_at, config.max_fit_frames, config.seed)
    z = extract(encoder.target_features, episodes, frames_at, 0, config.batch_size_eval, "target", encoder)
    return fit_decoder(z, gather_frames(episodes, frames_at), config, device)


# ----------------------------------------------------------------------------- per-sample measures


def moving_mask(frame_t: Tensor, frame_th: Tensor, threshold: float = 0.08) -> Tensor:
    """(B, 3, H, W) in [0, 1] -> (B, H, W) bool: mean absolute RGB change above `threshold`."""
    return (frame_th - frame_t).abs().mean(1) > threshold


def gap_closure(mse_copy: float, mse_pred: float, mse_oracle: float) -> float:
    """Eq. B.2: G = (MSE_copy - MSE_pred) / (MSE_copy - MSE_oracle); 0 for the copy, 1 for the oracle."""
    gap = mse_copy - mse_oracle
    return float("nan") if gap == 0 or not np.isfinite(gap) else float((mse_copy - mse_pred) / gap)


def change_map(a: Tensor, b: Tensor) -> Tensor:
    """(B, 3, H, W) x 2 -> (B, H, W) per-pixel RGB L2 norm of a - b."""
    return (a - b).norm(dim=1)


def pearson_per_sample(x: Tensor, y: Tensor) -> Tensor:
    """(B, H, W) x 2 -> (B,) Pearson correlation over pixels; NaN where a map is constant."""
    x, y = x.flatten(1).double(), y.flatten(1).double()
    x, y = x - x.mean(1, keepdim=True), y - y.mean(1, keepdim=True)
    den = x.norm(dim=1) * y.norm(dim=1)
    r = (x * y).sum(1) / den
    return torch.where(den > 0, r, torch.full_like(r, float("nan")))


def sample_stats(o_t: Tensor, o_th: Tensor, copy: Tensor, pred: Tensor, oracle: Tensor,
                 threshold: float = 0.08) -> dict[str, np.ndarray]:
    """Per-sample errors against o_{t+h} and change measures; all inputs (B, 3, H, W) in [0, 1]."""
    moving = moving_mask(o_t, o_th, threshold)
    actual = change_map(o_th, o_t)
    out = {"n_moving": moving.sum((1, 2))}
    for name, img in (("copy", copy), ("pred", pred), ("oracle", oracle)):
        se = ((img - o_th) ** 2).mean(1)  # (B, H, W) squared error, mean over RGB
        out[f"mse_{name}"] = se.mean((1, 2))
        out[f"sse_moving_{name}"] = (se * moving).sum((1, 2))  # pooled later over the split
    decoded, oracle_change = change_map(pred, copy), change_map(oracle, copy)
    out.update(actual_change=actual.mean((1, 2)), decoded_change=decoded.mean((1, 2)),
               oracle_change=oracle_change.mean((1, 2)), change_map_correlation=pearson_per_sample(decoded, actual),
               oracle_map_correlation=pearson_per_sample(oracle_change, actual))
    return {k: v.double().numpy() for k, v in out.items()}


def decode_clips(encoder, decoder: PixelDecoder, frames_t: np.ndarray, frames_th: np.ndarray):
    """uint8 (B, H, W, 3) x 2 -> (o_t, o_th, copy D(z_t), pred D(z_t + r_hat), oracle D(z_{t+h})),
    each float (B, 3, H, W) in [0, 1] (eq. B.1)."""
    z_t = encoder.target_features(frames_t).float()
    z_th = encoder.target_features(frames_th).float()
    r_hat = encoder.predict_residual(frames_t).float()
    dev = next(decoder.parameters()).device
    z_t, z_th, r_hat = z_t.to(dev), z_th.to(dev), r_hat.to(dev)
    o_t, o_th = to_float_images(frames_t), to_float_images(frames_th)
    return o_t, o_th, decoder(z_t).cpu(), decoder(z_t + r_hat).cpu(), decoder(z_th).cpu()


def forecast_samples(encoder, decoder: PixelDecoder, episodes: Sequence[Episode], starts: np.ndarray,
                     config: DecoderConfig = DecoderConfig()) -> dict[str, np.ndarray]:
    """Per-sample measures of every evaluation clip (n, 2) [episode_index, t], batched, no grad."""
    from predroute.diagnostics.probes import eval_mode

    parts = []
    with torch.no_grad(), eval_mode(encoder), eval_mode(decoder):
        for i in tqdm(range(0, len(starts), config.batch_size_eval), desc="forecasts", disable=None,
                      leave=False):
            rows = starts[i:i + config.batch_size_eval]
            imgs = decode_clips(encoder, decoder, gather_frames(episodes, rows),
                                gather_frames(episodes, rows, config.horizon))
            parts.append(sample_stats(*imgs, threshold=config.moving_threshold))
    samples = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    samples.update(episode=starts[:, 0].copy(), t=starts[:, 1].copy())
    return samples


# ----------------------------------------------------------------------------- summaries


def change_slope(decoded: np.ndarray, actual: np.ndarray) -> tuple[float, float]:
    """Least-squares (slope, intercept) of decoded vs actual change magnitude across samples."""
    if len(actual) < 2 or np.var(actual) == 0:
        return float("nan"), float("nan")
    slope, intercept = np.polyfit(actual, decoded, 1)
    return float(slope), float(intercept)


def split_metrics(samples: dict[str, np.ndarray], rows: np.ndarray,
                  config: DecoderConfig = DecoderConfig()) -> dict:
    """Gap closure (all and moving pixels), change slopes and change-map correlation of one split."""
    s = {k: v[np.asarray(rows, bool)] for k, v in samples.items()}
    keep = s["n_moving"] > config.min_moving_pixels
    n_mov = s["n_moving"][keep].sum()
    mse = {k: _mean(s[f"mse_{k}"]) for k in ("copy", "pred", "oracle")}
    mov = {k: s[f"sse_moving_{k}"][keep].sum() / n_mov if n_mov else float("nan")
           for k in ("copy", "pred", "oracle")}
    slope, intercept = change_slope(s["decoded_change"], s["actual_change"])
    o_slope, o_intercept = change_slope(s["oracle_change"], s["actual_change"])
    return {
        "n": int(len(s["n_moving"])), "n_moving_samples": int(keep.sum()),
        "gap_closure": gap_closure(mse["copy"], mse["pred"], mse["oracle"]),
        "gap_closure_moving": gap_closure(mov["copy"], mov["pred"], mov["oracle"]),
        "mse": mse, "mse_moving": {k: float(v) for k, v in mov.items()},
        "decoded_change_slope": slope, "decoded_change_intercept": intercept,
        "oracle_change_slope": o_slope, "oracle_change_intercept": o_intercept,
        "change_map_correlation": _median(s["change_map_correlation"]),
        "oracle_map_correlation": _median(s["oracle_map_correlation"]),
    }


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if len(x) else float("nan")


def _median(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.median(x)) if len(x) else float("nan")


CONVENTIONS = {
    "gap_closure": "eq. B.2 on MSEs pooled over the split (not an average of per-sample G)",
    "gap_closure_moving": "squared errors pooled over moving pixels; samples with <= min_moving_pixels excluded",
    "change_slope": "least squares with an intercept, decoded vs actual spatial-mean change magnitude",
    "change_map_correlation": "per-sample pixel-wise Pearson; median over the split's samples",
}


def summarize(samples: dict[str, np.ndarray], near: np.ndarray, config: DecoderConfig = DecoderConfig()) -> dict:
    """Table B.2's measures for the splits all / near / tail; near: (n,) bool per sample."""
    near = np.asarray(near, dtype=bool)
    splits = {"all": np.ones_like(near), "near": near, "tail": ~near}
    return {"splits": {k: split_metrics(samples, m, config) for k, m in splits.items()},
            "conventions": CONVENTIONS}


def per_sample_gap_closure(samples: dict[str, np.ndarray]) -> np.ndarray:
    """(n,) G of each sample on its moving pixels (only to choose examples; NaN where undefined)."""
    c, p, o = (samples[f"sse_moving_{k}"] for k in ("copy", "pred", "oracle"))
    with np.errstate(divide="ignore", invalid="ignore"):
        g = (c - p) / (c - o)
    return np.where(np.isfinite(g), g, np.nan)


def choose_example(samples: dict[str, np.ndarray], rows: np.ndarray,
                   config: DecoderConfig = DecoderConfig()) -> int | None:
    """Appendix B.2: within a split keep the half of samples with the largest moving area and pick
    the one closest to the split medians of gap closure and spatial agreement (change-map
    correlation), each distance scaled by the split's median absolute deviation."""
    g, rho = per_sample_gap_closure(samples), samples["change_map_correlation"]
    valid = np.asarray(rows, bool) & (samples["n_moving"] > config.min_moving_pixels) & np.isfinite(g) & np.isfinite(rho)
    idx = np.nonzero(valid)[0]
    if len(idx) == 0:
        return None
    med_g, med_r = np.median(g[idx]), np.median(rho[idx])
    scale_g = np.median(np.abs(g[idx] - med_g)) or 1.0
    scale_r = np.median(np.abs(rho[idx] - med_r)) or 1.0
    order = idx[np.argsort(-samples["n_moving"][idx], kind="stable")]
    half = order[: max(1, math.ceil(len(order) / 2))]
    dist = np.abs(g[half] - med_g) / scale_g + np.abs(rho[half] - med_r) / scale_r
    return int(half[np.argmin(dist)])


def example_arrays(encoder, decoder: PixelDecoder, episodes: Sequence[Episode], row: np.ndarray,
                   horizon: int = 24) -> dict[str, np.ndarray]:
    """One clip's images for a figure: frames and decodes (H, W, 3) float32 in [0, 1], change maps (H, W)."""
    from predroute.diagnostics.probes import eval_mode

    rows = np.asarray(row, dtype=np.int64).reshape(1, 2)
    with torch.no_grad(), eval_mode(encoder), eval_mode(decoder):
        o_t, o_th, copy, pred, oracle = decode_clips(encoder, decoder, gather_frames(episodes, rows),
                                                     gather_frames(episodes, rows, horizon))
    hwc = lambda x: x[0].permute(1, 2, 0).numpy().astype(np.float32)
    return {"episode": int(rows[0, 0]), "t": int(rows[0, 1]), "current": hwc(o_t), "future": hwc(o_th),
            "copy": hwc(copy), "pred": hwc(pred), "oracle": hwc(oracle),
            "actual_change": change_map(o_th, o_t)[0].numpy(), "decoded_change": change_map(pred, copy)[0].numpy(),
            "oracle_change": change_map(oracle, copy)[0].numpy()}


# ----------------------------------------------------------------------------- the evaluation


def run_decoder(encoder, episodes: Sequence[Episode], episode_ids: Sequence[int] | None = None,
                near_center: np.ndarray | None = None, config: DecoderConfig = DecoderConfig(),
                decoder: PixelDecoder | None = None, device: str | None = None) -> dict:
    """Decoded-forecast evaluation of a frozen `encoder` (Appendix B.2).

    encoder: any object with `target_features(images) -> (B, N, Dt)` and
    `predict_residual(images) -> (B, N, Dt)`. episode_ids: the held-out episodes (default: the
    validation episodes of `episode_split`), split into decoder-fit and evaluation episodes;
    near_center: (n_episodes,) bool (default `spatial_split(episodes)`). decoder: reuse an already
    fitted D (one shared decoder for a shared teacher space), else one is fitted here.
    Returns {"metrics": JSON-able (splits all/near/tail, conventions, episodes), "samples": per-sample
    numpy arrays (for `aggregate_seeds`), "examples": {"near"|"tail": arrays for the figure},
    "decoder": the fitted PixelDecoder}.
    """
    from predroute.data import clips

    if episode_ids is None:
        episode_ids = clips.episode_split(len(episodes))[1]
    if near_center is None:
        near_center = clips.spatial_split(episodes)
    fit_ids, eval_ids = decoder_episodes(episode_ids, config)
    if decoder is None:
        decoder = fit_decoder_for(encoder, episodes, fit_ids, config, device)
    starts = _draw(clips.clip_starts(episodes, config.horizon, eval_ids), config.max_eval_clips, config.seed)
    if len(starts) == 0:
        raise UserError(f"no clip of horizon {config.horizon} in the {len(eval_ids)} evaluation episodes")
    samples = forecast_samples(encoder, decoder, episodes, starts, config)
    samples["near"] = np.asarray(near_center, bool)[starts[:, 0]]
    metrics = summarize(samples, samples["near"], config)
    metrics.update(fit_episodes=fit_ids.tolist(), eval_episodes=eval_ids.tolist(),
                   config=dataclasses.asdict(config))
    examples = {}
    for split, rows in (("near", samples["near"]), ("tail", ~samples["near"])):
        i = choose_example(samples, rows, config)
        if i is not None:
            examples[split] = example_arrays(encoder, decoder, episodes, starts[i], config.horizon)
    return {"metrics": metrics, "samples": samples, "examples": examples, "decoder": decoder}


SEED_METRICS = ("gap_closure", "gap_closure_moving", "decoded_change_slope", "oracle_change_slope")


def aggregate_seeds(results: Sequence[dict]) -> dict:
    """Table B.2 over seeds: mean and std of gap closure and slopes per split; change-map correlation
    as the median pooled over every seed's samples with [min, max] of the per-seed medians.

    results: `run_decoder` outputs (only "metrics" and "samples" are read), one per seed.
    """
    out = {}
    for split in ("all", "near", "tail"):
        per = [r["metrics"]["splits"][split] for r in results]
        out[split] = {k: seed_cell([p[k] for p in per]) for k in SEED_METRICS}  # sample std (ddof=1)
        corr = [r["samples"]["change_map_correlation"][_split_rows(r["samples"], split)] for r in results]
        seed_medians = [_median(c) for c in corr]
        out[split]["change_map_correlation"] = {
            "pooled_median": _median(np.concatenate(corr)) if corr else float("nan"),
            "seed_median_min": _stat(np.min, seed_medians), "seed_median_max": _stat(np.max, seed_medians),
            "seeds": seed_medians}
    return out


def _stat(fn, values) -> float:
    """fn over the finite values (NaN when there are none: an empty split in every seed)."""
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(fn(x)) if len(x) else float("nan")


def _split_rows(samples: dict[str, np.ndarray], split: str) -> np.ndarray:
    near = np.asarray(samples["near"], bool)
    return {"all": np.ones_like(near), "near": near, "tail": ~near}[split]


# ----------------------------------------------------------------------------- the figure

FIGURE_COLUMNS = (("current", "current $o_t$"), ("future", "true future $o_{t+h}$"), ("copy", "copy $D(z_t)$"),
                  ("pred", r"prediction $D(z_t+\hat r_t)$"), ("oracle", "oracle $D(z_{t+h})$"),
                  ("actual_change", "actual change"), ("decoded_change", "decoded change"))


def plot_decoded_forecasts(examples: dict[str, dict[str, dict]], path: str | os.PathLike) -> str:
    """Figure 2(a): one row per (model, split) example, frames and decodes then change maps.

    examples: {model label: {"near"|"tail": `example_arrays` output}}. Writes a PNG atomically.
    """
    import textwrap

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(m, s, ex) for m, by_split in examples.items() for s, ex in by_split.items()]
    if not rows:
        raise UserError("plot_decoded_forecasts: no example to draw (every split had no moving sample)")
    fig, axes = plt.subplots(len(rows), len(FIGURE_COLUMNS), figsize=(1.9 * len(FIGURE_COLUMNS), 2.0 * len(rows)),
                             squeeze=False)
    for r, (model, split, ex) in enumerate(rows):
        vmax = float(max(ex["actual_change"].max(), ex["decoded_change"].max(), 1e-6))
        for c, (key, title) in enumerate(FIGURE_COLUMNS):
            ax = axes[r, c]
            img = ex[key]
            if img.ndim == 3:
                ax.imshow(np.clip(img, 0, 1))
            else:
                ax.imshow(img, cmap="magma", vmin=0, vmax=vmax)
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(title, fontsize=8)
        label = textwrap.fill(model, 30)  # long labels (a benchmark's inline variants) wrap beside their row
        axes[r, 0].set_ylabel(f"{label}\n{'near-center' if split == 'near' else 'spatial tail'}", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)

