"""LIBERO-layout HDF5 writer and reader: round trip, image conventions, official files, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from predroute.cli import main
from predroute.data.clips import spatial_split
from predroute.data.hdf5 import area_resize, describe, read_episodes, write_episodes
from predroute.data.schema import Episode, GroundTruth
from predroute.errors import GroundTruthUnavailable, UserError

NAMES = ["ketchup", "milk", "basket"]


def make_episode(seed: int, T: int = 10, H: int = 16, task_id: int = 0, wrist: bool = True) -> Episode:
    """Random frames with each object painted as one bright pixel at its (integer) gt centre."""
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 100, (T, H, H, 3), dtype=np.uint8)
    centers = rng.integers(0, H, (T, len(NAMES), 2)).astype(np.float32)
    for t in range(T):
        for k in range(len(NAMES)):
            frames[t, int(centers[t, k, 0]), int(centers[t, k, 1])] = (255, 50 * k, 200)
    gt = GroundTruth(
        object_centers_px=centers, object_names=list(NAMES), target_index=1,
        eef_px=rng.uniform(0, H - 1, (T, 2)).astype(np.float32),
        eef_pos=rng.normal(size=(T, 3)).astype(np.float32),
        object_pos=rng.normal(size=(T, len(NAMES), 3)).astype(np.float32),
        gripper=rng.uniform(size=T).astype(np.float32), success=np.arange(T) >= T - 3,
        wrist_object_centers_px=rng.uniform(0, H - 1, (T, len(NAMES), 2)).astype(np.float32),
        visible=rng.uniform(size=(T, len(NAMES))) > 0.2)
    return Episode(agentview=frames, actions=rng.uniform(-1, 1, (T, 7)).astype(np.float32),
                   instruction=f"pick up the {NAMES[1]} and place it in the basket ({task_id})",
                   task_id=task_id, suite="object",
                   wrist=rng.integers(0, 256, (T, H, H, 3), dtype=np.uint8) if wrist else None,
                   state=rng.normal(size=(T, 4)).astype(np.float32), gt=gt, meta={"seed": np.int64(seed)})


def assert_same(a: Episode, b: Episode) -> None:
    assert a.agentview.dtype == b.agentview.dtype == np.uint8
    assert a.agentview.tobytes() == b.agentview.tobytes()
    assert (a.wrist is None) == (b.wrist is None)
    if a.wrist is not None:
        assert a.wrist.tobytes() == b.wrist.tobytes()
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.state, b.state)
    assert (a.instruction, a.task_id, a.suite) == (b.instruction, b.task_id, b.suite)
    for field in ("object_centers_px", "eef_px", "eef_pos", "object_pos", "gripper", "success",
                  "wrist_object_centers_px", "visible"):
        np.testing.assert_allclose(getattr(a.gt, field), getattr(b.gt, field), atol=1e-5, err_msg=field)
    assert a.gt.object_names == b.gt.object_names and a.gt.target_index == b.gt.target_index


def test_round_trip_is_exact(tmp_path):
    episodes = [make_episode(s, T=8 + s, task_id=s % 2) for s in range(3)]
    path = write_episodes(tmp_path / "eps.hdf5", episodes, compression="gzip")
    back = read_episodes(path)
    assert len(back) == 3
    for a, b in zip(episodes, back, strict=True):
        assert_same(a, b)
    assert back[2].meta["seed"] == 2 and back[2].meta["demo"] == "demo_2"
    with h5py.File(path) as f:  # LIBERO's own bookkeeping is there for LIBERO-reading code
        data = f["data"]
        assert data.attrs["macros_image_convention"] == "opencv"
        assert data.attrs["total"] == 8 + 9 + 10 and data.attrs["num_demos"] == 3
        assert set(json.loads(data.attrs["problem_info"])) >= {"language_instruction", "problem_name"}
        assert data["demo_1"].attrs["num_samples"] == 9
        assert data["demo_0/dones"][-1] == 1 and data["demo_0/dones"][:-1].sum() == 0
        np.testing.assert_allclose(data["demo_0/obs/ee_pos"][()], episodes[0].gt.eef_pos)


def test_opengl_file_reads_upright_with_gt_rows_converted(tmp_path):
    ep = make_episode(0, T=6, H=12)
    path = write_episodes(tmp_path / "gl.hdf5", [ep], image_convention="opengl")
    with h5py.File(path) as f:  # stored bottom-up, gt rows in the stored orientation
        stored = f["data/demo_0/obs/agentview_rgb"][()]
        stored_px = f["data/demo_0/gt/object_centers_px"][()]
    np.testing.assert_array_equal(stored, ep.agentview[:, ::-1])
    np.testing.assert_allclose(stored_px[..., 0], 11 - ep.gt.object_centers_px[..., 0])
    np.testing.assert_allclose(stored_px[..., 1], ep.gt.object_centers_px[..., 1])
    r, c = stored_px[3, 2].astype(int)
    assert tuple(stored[3, r, c]) == (255, 100, 200)  # the marker pixel is where the stored gt says
    (back,) = read_episodes(path)
    assert_same(ep, back)
    r, c = back.gt.object_centers_px[3, 2].astype(int)
    assert tuple(back.agentview[3, r, c]) == (255, 100, 200)


def test_image_size_area_downsamples_and_scales_gt(tmp_path):
    ep = make_episode(1, T=4, H=16)
    ep.agentview[:] = 0
    ep.agentview[:, 6:8, 10:12] = 200  # a 2x2 object whose centre is (6.5, 10.5)
    ep.gt.object_centers_px[:, 0] = (6.5, 10.5)
    path = write_episodes(tmp_path / "a.hdf5", [ep], image_convention="opengl")
    (small,) = read_episodes(path, image_size=8, wrist=False)
    assert small.agentview.shape == (4, 8, 8, 3) and small.wrist is None
    r, c = small.gt.object_centers_px[0, 0]
    assert (r, c) == (3.0, 5.0) and small.agentview[0, 3, 5, 0] == 200 and small.agentview[0, 2, 5, 0] == 0
    blocks = ep.wrist.reshape(4, 8, 2, 8, 2, 3).astype(np.float64).mean(axis=(2, 4))
    np.testing.assert_array_equal(area_resize(ep.wrist, 8), np.floor(blocks + 0.5).astype(np.uint8))
    assert area_resize(ep.wrist, (4, 2)).shape == (4, 4, 2, 3)  # 4x8 boxes
    np.testing.assert_array_equal(area_resize(ep.wrist, (4, 2))[:, 1, 0],
                                  np.floor(ep.wrist[:, 4:8, :8].mean(axis=(1, 2)) + 0.5).astype(np.uint8))
    resized = area_resize(ep.wrist, 12)  # non-integer factor: torch's area mode
    assert resized.shape == (4, 12, 12, 3) and abs(float(resized.mean()) - float(ep.wrist.mean())) < 2


def test_folder_of_per_task_files(tmp_path):
    for task in (1, 0):
        write_episodes(tmp_path / f"task{task}_demo.hdf5", [make_episode(10 * task + i, task_id=task)
                                                           for i in range(2)])
    episodes = read_episodes(tmp_path)
    assert [e.task_id for e in episodes] == [0, 0, 1, 1]  # files in sorted order
    assert [Path(e.meta["source"]).name for e in episodes] == ["task0_demo.hdf5"] * 2 + ["task1_demo.hdf5"] * 2
    assert_same(episodes[3], make_episode(11, task_id=1))


def write_official(path: Path, instruction: str, n_demos: int, T: int = 7, H: int = 8) -> list[np.ndarray]:
    """A file shaped like LIBERO's create_dataset.py output: no gt/, no predroute attrs, opengl."""
    frames = []
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation",
                                                 "domain_name": "robosuite", "language_instruction": instruction})
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation"})
        data.attrs["macros_image_convention"] = "opengl"
        for i in range(n_demos):
            g = data.create_group(f"demo_{i}")
            img = np.full((T, H, H, 3), i, np.uint8)
            img[:, 0] = 255  # the top row as rendered, which the file stores last
            frames.append(img)
            g.create_dataset("obs/agentview_rgb", data=img[:, ::-1])
            g.create_dataset("obs/eye_in_hand_rgb", data=img[:, ::-1])
            g.create_dataset("obs/gripper_states", data=np.zeros((T, 2)))
            g.create_dataset("actions", data=np.zeros((T, 7), np.float64))
            g.create_dataset("robot_states", data=np.zeros((T, 9), np.float64))
            g.attrs["num_samples"] = T
    return frames


def test_official_files_without_gt_read_and_gt_features_say_so(tmp_path):
    folder = tmp_path / "libero_object"
    folder.mkdir()
    write_official(folder / "pick_up_the_milk_and_place_it_in_the_basket_demo.hdf5", "pick up the milk", 11)
    upright = write_official(folder / "pick_up_the_alphabet_soup_and_place_it_in_the_basket_demo.hdf5",
                             "pick up the alphabet soup", 2)
    episodes = read_episodes(folder)
    assert len(episodes) == 13 and all(e.gt is None for e in episodes)
    assert episodes[0].instruction == "pick up the alphabet soup" and episodes[0].task_id == 0
    # the benchmark's order, not the sorted folder's: milk is task 7 of libero_object (issue 16, item 5)
    assert episodes[2].instruction == "pick up the milk" and episodes[2].task_id == 7
    assert episodes[0].suite == "libero_object" and episodes[0].actions.dtype == np.float32
    np.testing.assert_array_equal(episodes[1].agentview, upright[1])  # upright again
    assert [e.meta["demo"] for e in episodes[2:]][-2:] == ["demo_9", "demo_10"]  # numeric order
    with pytest.raises(GroundTruthUnavailable, match="ground truth"):
        spatial_split(episodes)


# ------------------------------------------------------------------------------------ bad input
def run_inspect(capsys, path: Path) -> str:
    rc = main(["data", "inspect", str(path), "--out", str(path.parent / "sheet.png")])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert err.startswith("predroute: error: ") and str(path) in err
    return err


def good_file(tmp_path: Path) -> Path:
    return write_episodes(tmp_path / "good.hdf5", [make_episode(0, T=6)], compression="none")


def test_missing_and_not_hdf5_files(tmp_path, capsys):
    assert "no such file" in run_inspect(capsys, tmp_path / "absent.hdf5")
    text = tmp_path / "notes.hdf5"
    text.write_text("not an hdf5 file\n")
    assert "not a readable HDF5 file" in run_inspect(capsys, text)
    (tmp_path / "empty").mkdir()
    assert "no *.hdf5 files" in run_inspect(capsys, tmp_path / "empty")


def test_truncated_file(tmp_path, capsys):
    path = good_file(tmp_path)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    assert "not a readable HDF5 file" in run_inspect(capsys, path)


@pytest.mark.parametrize("key, replacement, expected", [
    ("data/demo_0/obs/agentview_rgb", None, "missing key 'data/demo_0/obs/agentview_rgb'"),
    ("data/demo_0/actions", None, "missing key 'data/demo_0/actions'"),
    ("data/demo_0/obs/agentview_rgb", np.zeros((6, 16, 16, 3), np.float32), "expected uint8"),
    ("data/demo_0/obs/agentview_rgb", np.zeros((6, 16, 16), np.uint8), "expected uint8 (T, H, W, 3)"),
    ("data/demo_0/actions", np.zeros((6, 6), np.float32), "expected float (T=6, 7) actions"),
    ("data/demo_0/actions", np.zeros((5, 7), np.float32), "expected float (T=6, 7) actions"),
    ("data/demo_0/gt/object_centers_px", np.zeros((6, 3, 3), np.float32), "expected float (T=6, K, 2)"),
    ("data/demo_0/gt/object_names", None, "missing key 'data/demo_0/gt/object_names'"),
    ("data", None, "missing key 'data'"),
])
def test_bad_keys_name_file_key_and_expectation(tmp_path, capsys, key, replacement, expected):
    path = good_file(tmp_path)
    with h5py.File(path, "a") as f:
        del f[key]
        if replacement is not None:
            f.create_dataset(key, data=replacement)
    err = run_inspect(capsys, path)
    assert expected in err and key.split("/")[-1] in err
    with pytest.raises(UserError, match=str(path)):
        read_episodes(path)


def test_corrupt_chunk_is_a_user_error(tmp_path):
    path = write_episodes(tmp_path / "c.hdf5", [make_episode(0, T=40)], compression="gzip")
    with h5py.File(path) as f:
        ds = f["data/demo_0/obs/agentview_rgb"]
        offset = ds.id.get_chunk_info(0).byte_offset
    raw = bytearray(path.read_bytes())
    raw[offset:offset + 64] = b"\xff" * 64  # garble the first compressed chunk
    path.write_bytes(bytes(raw))
    with pytest.raises(UserError, match="agentview_rgb' cannot be read"):
        read_episodes(path)


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    def episodes():
        yield make_episode(0)
        raise RuntimeError("renderer crashed")

    target = tmp_path / "out.hdf5"
    with pytest.raises(RuntimeError):
        write_episodes(target, episodes())
    assert list(tmp_path.iterdir()) == []
    good = write_episodes(target, [make_episode(1)])
    before = good.read_bytes()
    with pytest.raises(RuntimeError):
        write_episodes(target, episodes())
    assert good.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["out.hdf5"]


def test_describe_reads_no_frames_but_knows_the_demos(tmp_path):
    path = write_episodes(tmp_path / "d.hdf5", [make_episode(0, T=5, task_id=3, wrist=False)])
    (info,) = describe(path)
    assert (info.length, info.task_id, info.has_gt, info.has_wrist, info.image_shape) == (5, 3, True, False,
                                                                                         (16, 16, 3))


def test_official_task_ids_fall_back_to_folder_position_outside_libero_suites(tmp_path):
    folder = tmp_path / "my_demos"
    folder.mkdir()
    for name in ("b_demo.hdf5", "a_demo.hdf5", "pick_up_the_milk_and_place_it_in_the_basket_demo.hdf5"):
        write_official(folder / name, name, 1)
    assert [i.task_id for i in describe(folder)] == [0, 1, 2]  # not a LIBERO folder: sorted position


def test_sim_states_are_stored_as_libero_states_and_gt_can_be_added_later(tmp_path):
    from predroute.data.hdf5 import add_ground_truth

    ep = make_episode(0, T=6)
    ep.sim_states = np.arange(6 * 5, dtype=np.float64).reshape(6, 5) / 7
    path = write_episodes(tmp_path / "s.hdf5", [ep], image_convention="opengl")
    with h5py.File(path, "r") as f:
        states = f["data/demo_0/states"][()]
        del_ok = "gt" in f["data/demo_0"]
    assert states.dtype == np.float64 and del_ok
    np.testing.assert_array_equal(states, ep.sim_states)  # the simulator's, not the gt-derived ones
    moved = make_episode(1, T=6).gt  # another ground truth, same shapes
    add_ground_truth(path, {"demo_0": moved})
    back = read_episodes(path)[0]
    np.testing.assert_allclose(back.gt.object_centers_px, moved.object_centers_px)  # rows flipped twice
    np.testing.assert_array_equal(back.agentview, ep.agentview)  # the rest is untouched
    with pytest.raises(UserError, match="sim_states"):
        bad = make_episode(2, T=6)
        bad.sim_states = np.zeros((5, 3))
        write_episodes(tmp_path / "bad.hdf5", [bad])
