"""`predroute data compare`: statistics of synthetic sources with known answers (issue 17)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from predroute.cli import main
from predroute.data import compare as cmp
from predroute.data.hdf5 import write_episodes
from predroute.data.schema import Episode, GroundTruth
from predroute.errors import UserError


def episode(frames: np.ndarray, k: int = 3) -> Episode:
    T = len(frames)
    gt = GroundTruth(object_centers_px=np.zeros((T, k, 2), np.float32), object_names=[f"o{i}" for i in range(k)],
                     target_index=0, eef_px=np.zeros((T, 2), np.float32))
    return Episode(agentview=frames, actions=np.zeros((T, 7), np.float32), instruction="x", task_id=0,
                   suite="object", gt=gt)


def static_frames(T: int = 40, size: int = 32) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.repeat(rng.integers(0, 255, (1, size, size, 3), dtype=np.uint8), T, 0)


def square_frames(T: int = 40, size: int = 32, side: int = 4) -> np.ndarray:
    """A white square on black that jumps (no overlap) every frame, period 5: a clip moves 2 squares
    unless h is a multiple of 5."""
    f = np.zeros((T, size, size, 3), np.uint8)
    for t in range(T):
        r = 2 + 6 * (t % 5)
        f[t, r:r + side, 2:2 + side] = 255
    return f


def test_static_frames_never_move():
    assert cmp.moving_fractions(static_frames()).max() == 0.0
    assert cmp.mean_change(static_frames()) == 0.0


def test_moving_square_gives_its_area():
    f = square_frames()
    frac = cmp.moving_fractions(f, horizon=1)
    np.testing.assert_allclose(frac, 2 * 16 / 32 ** 2)
    # h = 25 is a multiple of the period 5: the square is back where it was, nothing moved
    assert cmp.moving_fractions(f, horizon=25).max() == 0.0
    np.testing.assert_allclose(cmp.moving_fractions(f, horizon=24), 2 * 16 / 32 ** 2)


def test_spectrum_of_a_grating_peaks_at_its_frequency():
    size, k = 32, 5
    x = np.arange(size)
    g = (127.5 + 100 * np.sin(2 * np.pi * k * x / size))[None, :].repeat(size, 0)
    img = np.repeat(g[None, ..., None], 3, -1).astype(np.uint8)
    spec = cmp.radial_spectrum(img)
    assert spec.argmax() == k
    bands = cmp.band_energies(spec)
    assert bands["4-8"] > 0.95


def test_spectrum_slope_of_a_power_law():
    """Noise shaped to power ~ f^-2 has a log-log slope near -2."""
    size = 64
    rng = np.random.default_rng(1)
    f = np.fft.fftfreq(size) * size
    r = np.hypot(*np.meshgrid(f, f, indexing="ij"))
    amp = np.where(r > 0, 1 / np.maximum(r, 1), 0.0)  # amplitude ~ 1/f -> power ~ 1/f^2
    imgs = []
    for _ in range(16):
        phase = np.exp(2j * np.pi * rng.random((size, size)))
        g = np.real(np.fft.ifft2(amp * phase))
        g = (g - g.min()) / (g.max() - g.min()) * 255
        imgs.append(np.repeat(g[..., None], 3, -1).astype(np.uint8))
    slope = cmp.spectrum_slope(cmp.radial_spectrum(np.stack(imgs)))
    assert -2.4 < slope < -1.6


def test_colour_stats_of_a_grey_and_a_red_image():
    grey = np.full((1, 4, 4, 3), 128, np.uint8)
    red = np.zeros((1, 4, 4, 3), np.uint8)
    red[..., 0] = 255
    assert cmp.colour_stats(grey)["saturation"] == 0.0
    assert cmp.colour_stats(red)["saturation"] == 1.0
    np.testing.assert_allclose(cmp.colour_stats(red)["mean_rgb"], [1.0, 0.0, 0.0])


def test_cli_writes_stats_and_checks_tolerance(tmp_path):
    a, b = tmp_path / "static.hdf5", tmp_path / "square.hdf5"
    write_episodes(a, [episode(static_frames()) for _ in range(2)])
    write_episodes(b, [episode(square_frames(T=50), k=5) for _ in range(2)])
    out = tmp_path / "out"
    assert main(["data", "compare", str(a), str(b), "--size", "32", "--out", str(out)]) == 0
    stats = json.loads((out / "stats.json").read_text())
    s, q = stats["sources"]["static"], stats["sources"]["square"]
    assert s["moving_fraction"]["mean"] == 0.0
    assert q["moving_fraction"]["mean"] == pytest.approx(2 * 16 / 32 ** 2)
    assert s["objects"] == 3 and q["objects"] == 5 and s["length"]["mean"] == 40
    assert s["areas"] is None  # not tabletop episodes: no id masks to measure
    text = (out / "compare.md").read_text()
    assert "static: moving_fraction DISAGREES" in text
    assert (out / "compare.png").stat().st_size > 0
    # an earlier stats.json is a source; a source agrees with itself
    assert main(["data", "compare", str(out / "stats.json"), str(b), "--size", "32", "--names", "x", "sq"]) == 0
    picked = cmp.compare_sources([f"{out / 'stats.json'}:static", b], 32, 100, 0, None, ["old", "new"])
    assert list(picked) == ["old", "new"] and picked["old"] == s
    with pytest.raises(UserError, match="no source 'nope'"):
        cmp.compare_sources([f"{out / 'stats.json'}:nope", b], 32, 100, 0, None)
    cmp_self = cmp.agreement(q, q)
    assert all(cmp_self.values())


def test_cli_refuses_one_source_and_a_wrong_stats_size(tmp_path):
    a = tmp_path / "static.hdf5"
    write_episodes(a, [episode(static_frames())])
    with pytest.raises(UserError, match="at least two"):
        cmp.compare_sources([a], 32, 10, 0, None)
    (tmp_path / "s.json").write_text(json.dumps({"size": 64, "sources": {}}))
    with pytest.raises(UserError, match="--size 32"):
        cmp.compare_sources([tmp_path / "s.json", a], 32, 10, 0, None)


def test_tabletop_areas_from_the_id_masks():
    from predroute.data.tabletop import generate_episode

    ep = generate_episode("object", 0, 3, size=32)
    ep.meta["perturb"] = None
    areas = cmp.tabletop_areas([ep], 1, every=8)
    assert areas is not None and 0 < areas["robot"] < 0.5 and 0 < areas["objects"] < 0.5 and 0 < areas["receptacle"] < 0.5
    ep.agentview = ep.agentview.copy()
    ep.agentview[0] ^= 1  # frames of other scene code: the masks would not be theirs
    assert cmp.tabletop_areas([ep], 1) is None
