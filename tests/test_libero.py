"""Real LIBERO scenes (issue 16): task order, ground truth on the rendered objects, collection with
resume, annotation by replay. Runs only with the `predroute[libero]` extra installed (README, "Real
LIBERO scenes"); otherwise every test here is skipped with the reason shown by `pytest -rs`.
About two minutes on one core: each rollout steps the real simulator and renders at 64 x 64.
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="needs the predroute[libero] extra: pip install -e '.[libero]'")

from predroute.cli import main  # noqa: E402
from predroute.data import libero  # noqa: E402
from predroute.data.hdf5 import describe, read_episodes  # noqa: E402
from predroute.data.libero_cli import annotate_libero  # noqa: E402
from predroute.data.libero_tasks import TASK_ORDER  # noqa: E402
from predroute.errors import UserError  # noqa: E402


def test_task_order_is_the_benchmarks_and_pro_variants_keep_it():
    for suite, names in TASK_ORDER.items():
        assert libero.task_names(suite) == list(names)
    assert libero.task_names("libero_object_lan") == list(TASK_ORDER["libero_object"])
    assert libero.task_names("libero_object_temp_x0.3") == list(TASK_ORDER["libero_object"])
    assert libero.task_id_of("libero_object", "x/pick_up_the_milk_and_place_it_in_the_basket_demo.hdf5") == 7
    with pytest.raises(UserError, match="not a task"):
        libero.task_id_of("libero_object", "pick_up_the_milk_demo.hdf5")
    with pytest.raises(UserError, match="not a LIBERO suite"):
        libero.task_names("object")


def test_ground_truth_centres_land_on_their_objects_in_the_upright_frame():
    scene = libero.LiberoScene("libero_object", 1, size=128)
    try:
        scene.reset(0)
        seg = scene.env.sim.render(camera_name=libero.CAMERA, height=128, width=128, segmentation=True)
        seg = seg[::-1, :, 1]  # geom ids, upright like the observation
        px = np.rint(scene.ground_truth()["object_centers_px"]).astype(int)
        hits = [seg[r, c] in set(g.geoms.tolist()) for (r, c), g in zip(px, scene.objects, strict=True)]
        flipped = [seg[127 - r, c] in set(g.geoms.tolist()) for (r, c), g in zip(px, scene.objects, strict=True)]
        assert sum(hits) >= len(hits) - 1 > sum(flipped)  # at most one occluded; upside down misses
        assert scene.object_names[scene.target] == "cream_cheese" and scene.object_names[scene.receptacle] == "basket"
    finally:
        scene.close()


def test_collect_writes_official_layout_resumes_and_annotation_replays_it(tmp_path, capsys):
    out = tmp_path / "libero_object"
    args = ["data", "collect-libero", "--out", str(out), "--episodes", "1", "--size", "64", "--max-steps", "300"]
    assert main(args) == 0
    file = out / "pick_up_the_alphabet_soup_and_place_it_in_the_basket_demo.hdf5"
    [info] = describe(out)
    assert (info.file, info.task_id, info.suite, info.convention, info.has_gt) == (file, 0, "libero_object",
                                                                                  "opengl", True)
    assert main(args) == 0  # resume: the quota is met, no new attempt
    assert "all      1        1" in capsys.readouterr().out
    [ep] = read_episodes(out)
    assert ep.gt.success[-1] and not ep.gt.success[0]
    with h5py.File(file, "r") as f:
        stored = f["data/demo_0/obs/agentview_rgb"][()]
        assert f["data/demo_0/states"].shape[0] == len(ep)
    np.testing.assert_array_equal(stored[:, ::-1], ep.agentview)  # stored upside down, read upright
    collected = ep.gt.object_centers_px.copy()

    assert main(["data", "annotate-libero", str(file)]) == 0
    [again] = read_episodes(out)
    # the replay is the rollout: positions after a step lag the stored state by one physics substep,
    # which moves a carried object by under a quarter pixel at 64 x 64
    np.testing.assert_allclose(again.gt.object_centers_px, collected, atol=0.25)

    with h5py.File(file, "r+") as f:  # a demo whose frames are not what its states render
        f["data/demo_0/obs/agentview_rgb"][5] = 255 - f["data/demo_0/obs/agentview_rgb"][5]
    before = file.read_bytes()
    with pytest.raises(UserError, match="demo_0 replay drifts"):
        annotate_libero(file)
    assert file.read_bytes() == before  # refused: the file is left as it was


def test_conditions_map_to_the_packages_pro_suites_and_environment_is_refused():
    from predroute.eval.libero import BACKEND, canonical_condition, variant

    want = {"none": "libero_object", "language": "libero_object_lan", "position": "libero_object_temp_x0.1",
            "position:y0.5": "libero_object_temp_y0.5", "object": "libero_object_object",
            "task": "libero_object_task", "swap": "libero_object_swap"}
    for spec, suite in want.items():
        assert variant("libero_object", canonical_condition(spec)) == suite
        assert libero.task_names(suite) == list(TASK_ORDER["libero_object"])  # shipped, same task order
    assert canonical_condition("position:x0.1") == "position"
    for bad in ("environment", "position:0.7", "blur:2"):
        with pytest.raises(UserError, match="--conditions"):
            canonical_condition(bad)
    assert BACKEND.n_tasks("libero_object") == 10 and BACKEND.max_steps("libero_object") == 280


def test_expert_on_the_batch_env_succeeds_and_perturbed_instructions_reach_the_policy():
    from predroute.eval.libero import BACKEND
    from predroute.eval.runner import rollout

    outcomes = {}
    for condition in ("none", "task"):
        env = BACKEND.make("libero_object", condition, 64, False)
        records, reels = rollout(env, BACKEND.expert(env), [1], [0], [11], film=[0])
        outcomes[condition] = {r["task"]: r for r in records}
        assert reels[0].shape[1:] == (64, 64, 3) and len(reels[0]) == outcomes[condition][1]["steps"] + 1
    assert all(r["success"] for r in outcomes["none"].values())
    assert outcomes["none"][1]["instruction"] == "pick the cream cheese and place it in the basket"
    # LIBERO-PRO's task family changes the goal: the instruction and the expert's target follow the BDDL
    assert outcomes["task"][1]["instruction"] != outcomes["none"][1]["instruction"]


def test_frames_stay_valid_after_other_episodes_of_the_batch_end():
    """Episodes of one batch end at different steps; the ones still running must keep rendering real
    frames (closing a finished scene's simulator used to blank the others' on-demand renders)."""
    from predroute.eval.libero import BACKEND
    from predroute.eval.runner import rollout

    env = BACKEND.make("libero_object", "none", 64, False)
    records, reels = rollout(env, BACKEND.expert(env), [1, 1, 1], [0, 1, 2], [5, 6, 7], film=[0, 1, 2])
    steps = sorted(r["steps"] for r in records)
    assert steps[0] < steps[-1]  # some episode outlived another
    longest = max(range(3), key=lambda i: len(reels[i]))
    means = reels[longest].reshape(len(reels[longest]), -1).mean(1)
    jumps = np.abs(np.diff(means))
    assert jumps.max() < 20, f"frame mean jumped by {jumps.max():.1f} at step {int(jumps.argmax())}"
    assert all(scene.closed for scene in env.episodes)  # all closed once the batch ended


def test_expert_belief_error_moves_its_grasp_and_drop_points_only():
    from predroute.data.libero import LiberoExpert, libero_belief

    scene = libero.LiberoScene("libero_object", 2, size=64)
    try:
        scene.reset(4)
        plain, zero = LiberoExpert(scene, 7), LiberoExpert(scene, 7, libero_belief(7, 0.0))
        off = np.array([[0.02, -0.01], [-0.03, 0.015]])
        moved = LiberoExpert(scene, 7, off)
        assert np.array_equal(plain.grasp, zero.grasp) and np.array_equal(plain.drop_xy, zero.drop_xy)
        assert np.allclose(moved.grasp[:2] - plain.grasp[:2], off[0]) and moved.grasp[2] == plain.grasp[2]
        assert np.allclose(moved.drop_xy - plain.drop_xy, off[1])
        assert np.array_equal(2 * libero_belief(7, 0.01), libero_belief(7, 0.02))
        with pytest.raises(ValueError, match="belief"):
            LiberoExpert(scene, 7, np.zeros(2))
    finally:
        scene.close()
