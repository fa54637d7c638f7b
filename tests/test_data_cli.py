"""`predroute data generate` and `predroute data inspect` through `predroute.cli.main`."""

from __future__ import annotations

import types

import matplotlib.image
import numpy as np
import pytest

from predroute.cli import main
from predroute.data import cli as data_cli
from predroute.data.contact_sheet import contact_sheet, frame_indices
from predroute.data.hdf5 import read_episodes, write_episodes
from predroute.data.schema import Episode, GroundTruth
from predroute.errors import UserError


def fake_episode(suite, task_id, seed, size=128, wrist=False, perturb=None, magnitude=1.0) -> Episode:
    """A stand-in rollout: frames drawn from the seed, one object square at a gt centre."""
    rng = np.random.default_rng(seed)
    T = 6 + seed % 3
    frames = rng.integers(0, 60, (T, size, size, 3), dtype=np.uint8)
    centers = np.tile(np.array([[size / 4, size / 4], [size / 2, 3 * size / 4]], np.float32), (T, 1, 1))
    for r, c in centers[0].astype(int):
        frames[:, r - 1:r + 2, c - 1:c + 2] = 240
    gt = GroundTruth(object_centers_px=centers, object_names=["milk", "basket"], target_index=0,
                     eef_px=np.full((T, 2), size / 2, np.float32))
    return Episode(agentview=frames, actions=np.zeros((T, 7), np.float32), instruction=f"task {task_id}",
                   task_id=task_id, suite=suite, wrist=frames.copy() if wrist else None, gt=gt,
                   meta={"seed": seed, "perturb": perturb, "magnitude": magnitude})


def fake_parse(spec: str):
    name, _, mag = spec.partition(":")
    if name not in ("blur", "position"):
        raise ValueError(f"unknown perturbation {name!r}")
    return name, float(mag or 1.0)


@pytest.fixture
def tabletop(monkeypatch):
    calls = []

    def generate_episode(*args, **kwargs):
        calls.append((args, kwargs))
        return fake_episode(*args, **kwargs)

    fake = types.SimpleNamespace(SUITES={"object": [None] * 3, "goal": [None] * 2},
                                 generate_episode=generate_episode, parse_perturbation=fake_parse)
    monkeypatch.setattr(data_cli, "_tabletop", lambda: fake)
    fake.calls = calls
    return fake


def test_generate_spreads_tasks_and_seeds_and_writes_a_readable_file(tmp_path, tabletop, capsys):
    out = tmp_path / "sub" / "obj.hdf5"
    rc = main(["data", "generate", "--suite", "object", "--episodes", "7", "--out", str(out), "--size", "16",
               "--perturb", "position:1.5", "--seed", "5", "--wrist"])
    assert rc == 0, capsys.readouterr().err
    tasks = [args[1] for args, _ in tabletop.calls]
    seeds = [args[2] for args, _ in tabletop.calls]
    assert tasks == [0, 1, 2, 0, 1, 2, 0] and len(set(seeds)) == 7
    assert seeds == [data_cli.episode_seed(5, i) for i in range(7)]
    assert tabletop.calls[0][1] == dict(size=16, wrist=True, perturb="position", magnitude=1.5)
    episodes = read_episodes(out)
    assert [e.task_id for e in episodes] == tasks and episodes[3].meta["seed"] == seeds[3]
    assert episodes[0].wrist is not None and episodes[0].agentview.shape[1:] == (16, 16, 3)
    np.testing.assert_array_equal(episodes[4].agentview, fake_episode("object", 1, seeds[4], 16).agentview)
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["obj.hdf5"]


def test_generate_bad_flags_and_a_crash_leave_no_file(tmp_path, tabletop, capsys):
    out = tmp_path / "x.hdf5"
    for flags, expected in ((["--suite", "kitchen"], "unknown suite"),
                            (["--perturb", "rain:2"], "--perturb 'rain:2'"),
                            (["--episodes", "0"], "expected at least 1 episode")):
        assert main(["data", "generate", "--out", str(out), *flags]) == 2
        err = capsys.readouterr().err.strip()
        assert expected in err and len(err.splitlines()) == 1 and "Traceback" not in err

    def crash(suite, task_id, seed, **kwargs):
        if task_id == 2:
            raise RuntimeError("expert diverged")
        return fake_episode(suite, task_id, seed, **kwargs)

    tabletop.generate_episode = crash
    with pytest.raises(RuntimeError):
        main(["data", "generate", "--out", str(out), "--episodes", "5", "--size", "16"])
    assert list(tmp_path.iterdir()) == []


def test_inspect_prints_tasks_and_keys_and_writes_a_sheet(tmp_path, capsys):
    folder = tmp_path / "libero_fake"
    folder.mkdir()
    for task in (0, 1):
        write_episodes(folder / f"task{task}.hdf5", [fake_episode("object", task, s, 24) for s in range(3)])
    assert main(["data", "inspect", str(folder), "--frames", "4"]) == 0
    out = capsys.readouterr().out
    assert "6 episodes" in out and "task 0" in out and "task 1" in out
    assert "obs/agentview_rgb" in out and "gt/object_centers_px" in out and "6/7.0/8" in out
    sheet = tmp_path / "libero_fake_sheet.png"
    image = matplotlib.image.imread(sheet)
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
    assert main(["data", "inspect", str(folder / "task1.hdf5"), "--out", str(tmp_path / "one.png")]) == 0
    assert "3 episodes" in capsys.readouterr().out and (tmp_path / "one.png").exists()


def test_contact_sheet_draws_the_markers(tmp_path):
    ep = fake_episode("object", 0, 1, 32)
    plain = Episode(**{**ep.__dict__, "gt": None})
    with_gt = matplotlib.image.imread(contact_sheet([ep], tmp_path / "a.png", frames=3, titles=["t"]))
    without = matplotlib.image.imread(contact_sheet([plain], tmp_path / "b.png", frames=3, titles=["t"]))
    assert with_gt.shape == without.shape
    red = (with_gt[..., 0] > 0.9) & (with_gt[..., 1] < 0.2) & (with_gt[..., 2] < 0.2)  # the target square
    assert red.sum() > 20 and not ((without[..., 0] > 0.9) & (without[..., 1] < 0.2) & (without[..., 2] < 0.2)).any()
    assert frame_indices(100, 6).tolist() == [0, 20, 40, 59, 79, 99] and frame_indices(3, 6).tolist() == [0, 1, 2]


def test_generate_requires_known_compression(tmp_path, tabletop):
    with pytest.raises(UserError, match="compression"):
        data_cli.generate(out=tmp_path / "a.hdf5", episodes=1, size=16, compression="zstd")


def test_generate_with_the_tabletop_round_trips_through_an_opengl_file(tmp_path, capsys):
    from predroute.data.tabletop import generate_episode

    out = tmp_path / "obj.hdf5"
    assert main(["data", "generate", "--suite", "object", "--episodes", "2", "--size", "32", "--seed", "7",
                 "--wrist", "--image-convention", "opengl", "--out", str(out)]) == 0
    episodes = read_episodes(out)
    for i, ep in enumerate(episodes):
        direct = generate_episode("object", i, data_cli.episode_seed(7, i), size=32, wrist=True)
        assert ep.agentview.tobytes() == direct.agentview.tobytes() and ep.wrist.tobytes() == direct.wrist.tobytes()
        np.testing.assert_allclose(ep.gt.object_centers_px, direct.gt.object_centers_px, atol=1e-4)
        np.testing.assert_allclose(ep.gt.eef_px, direct.gt.eef_px, atol=1e-4)
        np.testing.assert_array_equal(ep.state, direct.state)
        assert ep.gt.object_names == direct.gt.object_names and ep.instruction == direct.instruction
    assert main(["data", "inspect", str(out), "--out", str(tmp_path / "s.png")]) == 0
    assert "pick up the" in capsys.readouterr().out and (tmp_path / "s.png").stat().st_size > 0
