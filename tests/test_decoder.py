"""Decoded-forecast evaluation (Appendix B.2): gap closure, moving pixels, slopes, examples, figure."""

import dataclasses

import numpy as np
import pytest
import torch

from predroute.data.schema import Episode, GroundTruth
from predroute.diagnostics.decoder import (
    DecoderConfig,
    aggregate_seeds,
    change_slope,
    choose_example,
    decoder_episodes,
    decoder_loss,
    fit_decoder,
    gap_closure,
    get_decoder_preset,
    moving_mask,
    pearson_per_sample,
    plot_decoded_forecasts,
    run_decoder,
    split_metrics,
    to_float_images,
)

SIZE, GRID, HORIZON = 16, 4, 4


def _episode(task: int, seed: int, T: int = 12) -> Episode:
    """A 4x4 bright square sliding across a dim background (frame 0's position sets the split)."""
    rng = np.random.default_rng(seed)
    r0, c0 = rng.integers(0, 8, size=2)
    frames = np.full((T, SIZE, SIZE, 3), 30, np.uint8)
    frames[..., task % 3] += np.uint8(20 * (seed % 3))
    centers = np.zeros((T, 1, 2), np.float32)
    for t in range(T):
        c = min(c0 + t, SIZE - 4)
        frames[t, r0:r0 + 4, c:c + 4] = 230
        centers[t, 0] = (r0 + 2, c + 2)
    gt = GroundTruth(object_centers_px=centers, object_names=["cube"], target_index=0,
                     eef_px=np.zeros((T, 2), np.float32))
    return Episode(agentview=frames, actions=np.zeros((T, 7), np.float32), instruction="push", task_id=task,
                   suite="object", gt=gt)


class _PatchEncoder:
    """target_features: each 4x4 patch pooled to 2x2 RGB means, (B, 16, 12). predict_residual is the
    copy (zero) or the oracle (the true z_{t+h} - z_t, looked up from the frame)."""

    def __init__(self, episodes, mode: str):
        self.mode = mode
        self.future = {ep.agentview[t].tobytes(): ep.agentview[t + HORIZON]
                       for ep in episodes for t in range(len(ep) - HORIZON)}

    def target_features(self, images):
        x = torch.nn.functional.avg_pool2d(to_float_images(images), 2)  # (B, 3, 8, 8)
        B = x.shape[0]
        x = x.reshape(B, 3, GRID, 2, GRID, 2).permute(0, 2, 4, 1, 3, 5)
        return x.reshape(B, GRID * GRID, 12)

    def predict_residual(self, images):
        z = self.target_features(images)
        if self.mode == "copy":
            return torch.zeros_like(z)
        future = np.stack([self.future[np.asarray(im).tobytes()] for im in images])
        return self.target_features(future) - z


SMOKE = dataclasses.replace(get_decoder_preset("smoke"), horizon=HORIZON, steps=30, batch_size=16,
                            max_fit_frames=64, max_eval_clips=64, min_moving_pixels=4)


@pytest.fixture(scope="module")
def world():
    return [_episode(task, seed=10 * task + i) for task in range(2) for i in range(5)]


@pytest.fixture(scope="module")
def copy_and_oracle(world):
    copy = run_decoder(_PatchEncoder(world, "copy"), world, episode_ids=range(len(world)), config=SMOKE)
    oracle = run_decoder(_PatchEncoder(world, "oracle"), world, episode_ids=range(len(world)), config=SMOKE,
                         decoder=copy["decoder"])
    return copy, oracle


def test_gap_closure_is_zero_for_the_copy_and_one_for_the_oracle(copy_and_oracle):
    copy, oracle = copy_and_oracle
    for split in ("all", "near", "tail"):
        c, o = copy["metrics"]["splits"][split], oracle["metrics"]["splits"][split]
        assert c["n"] > 0 and c["n_moving_samples"] > 0
        assert c["gap_closure"] == 0.0 and c["gap_closure_moving"] == 0.0
        assert o["gap_closure"] == pytest.approx(1.0, abs=1e-4)
        assert o["gap_closure_moving"] == pytest.approx(1.0, abs=1e-4)
        assert c["decoded_change_slope"] == 0.0  # a copy decodes no change at all
        assert o["decoded_change_slope"] == pytest.approx(o["oracle_change_slope"], abs=1e-4)
    assert copy["metrics"]["splits"]["all"]["n"] == (copy["metrics"]["splits"]["near"]["n"]
                                                     + copy["metrics"]["splits"]["tail"]["n"])


def test_decoder_and_evaluation_episodes_are_disjoint(copy_and_oracle, world):
    m = copy_and_oracle[0]["metrics"]
    assert not set(m["fit_episodes"]) & set(m["eval_episodes"])
    assert set(copy_and_oracle[0]["samples"]["episode"]) <= set(m["eval_episodes"])
    fit, ev = decoder_episodes(np.arange(50), DecoderConfig())
    assert (len(fit), len(ev)) == (35, 15) and not set(fit) & set(ev)
    fit, ev = decoder_episodes(np.arange(10), DecoderConfig())
    assert (len(fit), len(ev)) == (7, 3) and not set(fit) & set(ev)


def test_examples_are_arrays_for_the_figure(copy_and_oracle, tmp_path):
    oracle = copy_and_oracle[1]
    assert set(oracle["examples"]) == {"near", "tail"}
    ex = oracle["examples"]["tail"]
    assert ex["current"].shape == (SIZE, SIZE, 3) and ex["pred"].shape == (SIZE, SIZE, 3)
    assert ex["actual_change"].shape == (SIZE, SIZE) and ex["decoded_change"].shape == (SIZE, SIZE)
    path = plot_decoded_forecasts({"oracle": oracle["examples"], "copy": copy_and_oracle[0]["examples"]},
                                  tmp_path / "fig" / "decoded.png")
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    assert list((tmp_path / "fig").iterdir()) == [tmp_path / "fig" / "decoded.png"]  # no temp file left


def test_moving_mask_uses_the_mean_absolute_rgb_change():
    a = torch.zeros(1, 3, 2, 2)
    b = a.clone()
    b[0, 0, 0, 0] = 0.2  # mean over RGB 0.067: not moving
    b[0, 0, 0, 1] = 0.25  # 0.083: moving
    b[0, :, 1, 0] = 0.081  # 0.081 in every channel: moving
    assert moving_mask(a, b, 0.08)[0].tolist() == [[False, True], [True, False]]


def test_samples_with_at_most_20_moving_pixels_are_excluded_from_moving_results():
    # Sample 0 has exactly 20 moving pixels (excluded) and a huge error; sample 1 has 21.
    samples = {
        "n_moving": np.array([20.0, 21.0]),
        "sse_moving_copy": np.array([100.0, 4.2]), "sse_moving_pred": np.array([0.0, 2.1]),
        "sse_moving_oracle": np.array([0.0, 0.0]),
        "mse_copy": np.array([1.0, 1.0]), "mse_pred": np.array([0.5, 0.5]), "mse_oracle": np.array([0.0, 0.0]),
        **{k: np.array([0.1, 0.2]) for k in ("decoded_change", "oracle_change", "actual_change",
                                             "change_map_correlation", "oracle_map_correlation")},
    }
    m = split_metrics(samples, np.array([True, True]), DecoderConfig())
    assert m["n_moving_samples"] == 1 and m["n"] == 2
    assert m["gap_closure_moving"] == pytest.approx(0.5)  # sample 1 alone; sample 0 would give ~1
    assert m["gap_closure"] == pytest.approx(0.5)  # all-pixel results keep both samples


def test_gap_closure_definition_and_degenerate_gap():
    assert gap_closure(4.0, 4.0, 1.0) == 0.0 and gap_closure(4.0, 1.0, 1.0) == 1.0
    assert gap_closure(4.0, 2.5, 1.0) == pytest.approx(0.5)
    assert np.isnan(gap_closure(1.0, 0.5, 1.0))


def test_change_slope_and_map_correlation():
    x = np.linspace(0, 1, 20)
    assert change_slope(2 * x + 1, x) == pytest.approx((2.0, 1.0))
    maps = torch.rand(3, 5, 5, generator=torch.Generator().manual_seed(0))
    r = pearson_per_sample(maps, 2 * maps + 3)
    assert torch.allclose(r, torch.ones(3, dtype=torch.float64))
    assert torch.isnan(pearson_per_sample(torch.ones(1, 5, 5), maps[:1]))[0]


def test_example_is_chosen_from_the_half_with_the_largest_moving_area():
    n = 10
    samples = {"n_moving": np.arange(100, 100 + n, dtype=float),
               "sse_moving_copy": np.full(n, 2.0), "sse_moving_oracle": np.zeros(n),
               "sse_moving_pred": np.linspace(0.0, 2.0, n), "change_map_correlation": np.linspace(1, 0, n)}
    # The split medians sit at samples 4-5 (small moving areas); the closest of the top half is 5.
    assert choose_example(samples, np.ones(n, bool), DecoderConfig()) == 5
    rows = np.zeros(n, bool)
    rows[:3] = True
    assert choose_example(samples, rows, DecoderConfig()) in (1, 2)
    assert choose_example(samples, np.zeros(n, bool), DecoderConfig()) is None


def test_fit_decoder_learns_and_never_sends_gradient_to_features(world):
    enc = _PatchEncoder(world, "copy")
    frames = np.concatenate([ep.agentview for ep in world[:4]])
    z = enc.target_features(frames).requires_grad_(True)
    cfg = dataclasses.replace(SMOKE, steps=60, lr=3e-3)
    before = fit_decoder(z, frames, dataclasses.replace(cfg, steps=1))
    after = fit_decoder(z, frames, cfg)
    target = to_float_images(frames)
    with torch.no_grad():
        assert decoder_loss(after(z), target) < 0.7 * decoder_loss(before(z), target)
    assert z.grad is None


def test_aggregate_seeds_pools_the_correlation_median_and_ranges_seed_medians():
    def fake(corrs, g):
        near = np.array([True] * len(corrs))
        split = {"gap_closure": g, "gap_closure_moving": g, "decoded_change_slope": g, "oracle_change_slope": 1.0}
        return {"metrics": {"splits": {"all": split, "near": split, "tail": split}},
                "samples": {"near": near, "change_map_correlation": np.array(corrs)}}

    agg = aggregate_seeds([fake([0.1, 0.2, 0.3], 0.4), fake([0.5, 0.6, 0.7, 0.8, 0.9, 0.95], 0.6)])
    assert agg["all"]["gap_closure"]["mean"] == pytest.approx(0.5)
    assert agg["all"]["gap_closure"]["std"] == pytest.approx(0.1 * 2**0.5)  # sample std (ddof=1), as every table
    corr = agg["all"]["change_map_correlation"]
    assert corr["pooled_median"] == pytest.approx(0.6)  # median of all nine samples, not of the seeds
    assert (corr["seed_median_min"], corr["seed_median_max"]) == pytest.approx((0.2, 0.75))


def test_edge_term_ignores_a_constant_offset_and_penalises_blur():
    target = torch.zeros(1, 3, 8, 8)
    target[..., 2:6, 2:6] = 1.0
    blurred = torch.nn.functional.avg_pool2d(target, 3, stride=1, padding=1, count_include_pad=False)
    shifted = (target + 0.1).clamp(0, 1.1)
    edge = lambda p: float(decoder_loss(p, target, 0.0, 1.0) - decoder_loss(p, target, 0.0, 0.0))
    assert edge(target) == 0.0
    assert edge(shifted) == pytest.approx(0.0, abs=1e-7)
    assert edge(blurred) > 0.1
    assert float(decoder_loss(blurred, target, 0.5, 0.0)) == pytest.approx(
        float(torch.nn.functional.l1_loss(blurred, target) + 0.5 * torch.nn.functional.mse_loss(blurred, target)))


@pytest.mark.parametrize("edge_weight", [0.0, 1.0])
def test_a_fitted_decoder_recovers_the_oracle_change_slope(world, edge_weight):
    """Calibration (Appendix B.2): on features that determine the frame, a decoder fitted long enough
    decodes the oracle change at its true magnitude (slope ~1), while an underfitted one damps it."""
    cfg = dataclasses.replace(SMOKE, steps=400, lr=3e-3, edge_weight=edge_weight, max_fit_frames=128)
    enc = _PatchEncoder(world, "oracle")
    slope = lambda c: run_decoder(enc, world, episode_ids=range(len(world)), config=c)["metrics"]["splits"]["all"][
        "oracle_change_slope"]
    assert 0.85 < slope(cfg) < 1.15
    assert slope(dataclasses.replace(cfg, steps=5)) < 0.5


def test_calibration_spread_separates_the_decoders_draw_from_the_runs():
    """benchmarks/decoder_calibration.py --spread: per (run, decoder config apart from its seed) the slope
    of every decoder seed; per interface the pooled std, the within-run std and the std of run means."""
    import importlib.util
    from pathlib import Path

    from predroute.diagnostics.decoder import get_decoder_preset

    path = Path(__file__).parents[1] / "benchmarks" / "decoder_calibration.py"
    spec = importlib.util.spec_from_file_location("decoder_calibration", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    cpu = dataclasses.asdict(get_decoder_preset("cpu"))
    row = lambda run, seed, slope, **over: {"run": run, "interface": "vision", "oracle_slope": slope,
                                            "config": {**cpu, "seed": seed, **over}}
    rows = [row("a", 0, 0.9), row("a", 1, 1.0), row("b", 0, 0.8), row("b", 1, 0.9),
            row("a", 0, 0.5, max_eval_clips=640)]  # another decoder config: its own line, not pooled
    text = bench.spread_table(rows)
    assert "| a | cpu | 0.900 | 1.000 | 0.950 | 0.071 |" in text
    assert "| a | max_eval_clips=640 | 0.500 |  | 0.500 | nan |" in text
    # pooled over the four cpu fits: mean 0.9, std 0.082; within each run 0.071; run means 0.95, 0.85 -> 0.071
    assert "| vision (2 runs) | 4 | 0.900 ± 0.082 | 0.071 | 0.071 |" in text
