"""The embedded tabletop benchmark (issue 2, item 3): determinism, ground truth, expert, perturbations."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from predroute.data.schema import Episode
from predroute.data.tabletop import (
    PERTURBATIONS,
    SUITES,
    ScriptedExpert,
    TabletopEnv,
    generate_episode,
    parse_perturbation,
    sample_scene,
)
from predroute.data.tabletop.perturb import apply_perturbation
from predroute.data.tabletop.render import Style, render_full, table_image
from predroute.data.tabletop.tasks import SPREAD, TRUNCATE
from predroute.errors import UserError


def _arrays(ep: Episode) -> dict[str, np.ndarray]:
    out = {"agentview": ep.agentview, "actions": ep.actions, "state": ep.state}
    if ep.wrist is not None:
        out["wrist"] = ep.wrist
    for f in fields(ep.gt):
        v = getattr(ep.gt, f.name)
        if isinstance(v, np.ndarray):
            out["gt." + f.name] = v
    return out


def _scene_diff(a, b) -> set[str]:
    """Names of Scene fields that differ."""
    out = set()
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        same = np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y
        if not same:
            out.add(f.name)
    return out


def test_same_seed_gives_byte_identical_episodes():
    a = generate_episode("spatial", 3, seed=7, size=32, wrist=True)
    b = generate_episode("spatial", 3, seed=7, size=32, wrist=True)
    for key, x in _arrays(a).items():
        y = _arrays(b)[key]
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), key
    assert a.instruction == b.instruction and a.meta == b.meta


def test_episode_schema_and_ground_truth_shapes():
    ep = generate_episode("object", 2, seed=1, size=40, wrist=True)
    T, K = len(ep), len(ep.gt.object_names)
    assert ep.agentview.shape == (T, 40, 40, 3) and ep.agentview.dtype == np.uint8
    assert ep.wrist.shape == (T, 40, 40, 3) and ep.actions.shape == (T, 7) and ep.actions.dtype == np.float32
    assert ep.state.shape == (T, 7) and ep.state.dtype == np.float32
    assert ep.gt.object_centers_px.shape == (T, K, 2) and ep.gt.wrist_object_centers_px.shape == (T, K, 2)
    assert ep.gt.eef_px.shape == (T, 2) and ep.gt.eef_pos.shape == (T, 3) and ep.gt.object_pos.shape == (T, K, 3)
    assert ep.gt.gripper.shape == (T,) and ep.gt.success.shape == (T,) and ep.gt.visible.shape == (T, K)
    assert ep.gt.object_names[ep.gt.target_index] == "salad_dressing" == ep.meta["training_instruction"].split(
        "the ")[1].split(" and")[0].replace(" ", "_")
    np.testing.assert_allclose(ep.state[:, :3], ep.gt.eef_pos)  # proprio is the true eef position
    np.testing.assert_allclose(ep.state[:, 6], ep.gt.gripper)
    assert ep.gt.success[-1] and not ep.gt.success[0]
    assert 60 <= T <= 250, T  # many clip starts for h = 24
    assert np.abs(ep.actions).max() <= 1.0
    assert np.median(np.linalg.norm(ep.actions[:, :3], axis=1)) < 0.5  # a step is a fraction of the range
    assert set(np.unique(ep.actions[:, 6])) <= {-1.0, 1.0}


def test_target_visibly_moves():
    ep = generate_episode("object", 0, seed=3)
    c = ep.gt.object_centers_px[:, ep.gt.target_index]
    assert np.linalg.norm(c[-1] - c[0]) > 15  # pixels at 128 x 128
    t = len(ep) // 2
    assert np.abs(ep.agentview[t + 24].astype(int) - ep.agentview[t].astype(int)).sum() > 0


def _rollout(env: TabletopEnv, seed: int):
    obs = env.reset(seed)
    expert = ScriptedExpert(env.scene, seed)
    yield obs
    while True:
        obs, _, term, trunc, _ = env.step(expert.act(env.world))
        yield obs
        if term or trunc:
            return


def test_center_pixels_belong_to_their_objects_in_an_independent_raycast():
    """The fast sprite renderer versus a full ray cast of the same world state, every 8th frame."""
    env = TabletopEnv("goal", 4, size=64)
    checked = agree_px = 0
    for t, _obs in enumerate(_rollout(env, seed=2)):
        gt = env.ground_truth()
        if t % 8:
            continue
        w = env.world
        _, ref_ids = render_full(env.renderer.cam, w.bodies, w.base, env.scene.style, w.eef, w.opening)
        agree_px += (ref_ids == env.ids).mean()
        idx = np.rint(gt["object_centers_px"]).astype(int)
        for k in np.flatnonzero(gt["visible"]):
            assert ref_ids[idx[k, 0], idx[k, 1]] == k + 1, (t, k)
            checked += 1
    frames = t // 8 + 1
    assert agree_px / frames > 0.97
    assert checked > 0.85 * frames * len(env.world.bodies)  # most objects are visible most of the time


def test_visible_centres_are_drawn_pixels():
    env = TabletopEnv("object", 5, size=64)
    obs = env.reset(0)
    gt = env.ground_truth()
    empty = (table_image(env.renderer.cam, Style()).rgb * 255 + 0.5).astype(np.uint8)
    idx = np.rint(gt["object_centers_px"]).astype(int)
    assert gt["visible"].all()  # a training layout starts with everything in view and apart
    for k in range(len(idx)):
        assert np.abs(obs["agentview"][idx[k, 0], idx[k, 1]].astype(int) - empty[idx[k, 0], idx[k, 1]]).sum() > 20


@pytest.mark.parametrize("suite", list(SUITES))
def test_expert_succeeds_in_every_suite(suite):
    for task_id, seed in ((0, 11), (4, 12), (9, 13)):
        ep = generate_episode(suite, task_id, seed, size=32)
        assert ep.meta["success"], (suite, task_id, seed, ep.instruction)
        assert ep.gt.success[-1] and ep.gt.success.sum() == 1  # the episode ends at success


def test_suites_are_shaped_like_libero():
    assert set(SUITES) == {"object", "spatial", "goal", "long"} and all(len(t) == 10 for t in SUITES.values())
    objs = [t.objects[t.target_index] for t in SUITES["object"]]
    assert len(set(objs)) == 10
    assert all(t.instruction == f"pick up the {t.objects[t.target_index].replace('_', ' ')}"
               .replace("cream cheese", "cream cheese box") + " and place it in the basket" for t in SUITES["object"])
    for t in SUITES["spatial"]:  # the target has an identical twin
        assert t.objects.count(t.objects[t.target_index]) == 2
    assert len({(t.objects, t.means) for t in SUITES["goal"]}) == 1  # one scene
    assert len({t.goals for t in SUITES["goal"]}) == 10  # ten goals
    assert all(len(t.goals) == 2 for t in SUITES["long"])


def test_layouts_follow_task_distributions():
    task = SUITES["object"][3]
    xy = np.stack([sample_scene(task, s).xy for s in range(40)])
    off = np.linalg.norm(xy - np.asarray(task.means), axis=-1)
    assert off.max() <= TRUNCATE * SPREAD + 1e-9
    assert off[:, task.target_index].std() > 0.004  # the near-center / tail split has something to split
    assert len({x.tobytes() for x in xy}) == 40  # different seeds, different layouts
    other = sample_scene(SUITES["object"][4], 0).means[1]
    assert not np.allclose(other, task.means[1])  # means are task-specific


def test_parse_perturbation():
    assert parse_perturbation("position:0.5") == ("position", 0.5)
    assert parse_perturbation("blur") == ("blur", 1.0)
    assert parse_perturbation(None) == (None, 0.0)
    for bad in ("wind", "blur:abc", "blur:-1"):
        with pytest.raises(UserError):
            parse_perturbation(bad)
    with pytest.raises(UserError):
        TabletopEnv("object", 0, perturb="nonsense")


def test_blur_changes_only_the_main_camera():
    a = generate_episode("object", 1, seed=4, size=32, wrist=True)
    b = generate_episode("object", 1, seed=4, size=32, wrist=True, perturb="blur")
    assert a.wrist.tobytes() == b.wrist.tobytes() and a.state.tobytes() == b.state.tobytes()
    assert a.actions.tobytes() == b.actions.tobytes()
    assert a.gt.object_centers_px.tobytes() == b.gt.object_centers_px.tobytes()
    assert a.agentview.shape == b.agentview.shape and a.agentview.tobytes() != b.agentview.tobytes()
    # blur smooths: neighbouring pixels differ less
    def rough(x):
        return np.abs(np.diff(x.astype(int), axis=2)).mean()
    assert rough(b.agentview) < 0.8 * rough(a.agentview)


EXPECTED = {"language": {"instruction"}, "position": {"xy"}, "object": {"bodies"}, "task": {"goals", "instruction"},
            "environment": {"style", "bodies", "names", "xy", "on", "means"}, "blur": {"blur"}}


@pytest.mark.parametrize("name", PERTURBATIONS)
def test_each_perturbation_changes_only_what_it_names(name):
    for suite in SUITES:
        for task in SUITES[suite][:10:3]:
            base = sample_scene(task, 5)
            pert = apply_perturbation(sample_scene(task, 5), task, name, 1.0, seed=5)
            diff = _scene_diff(base, pert)
            assert diff and diff <= EXPECTED[name], (suite, task.task_id, name, diff)
            _check_family(name, task, base, pert)


def _check_family(name, task, base, pert):
    training = {t.instruction for tasks in SUITES.values() for t in tasks}
    k = len(base.names)
    if name == "language":
        assert pert.instruction not in training
    elif name == "position":
        moved = np.flatnonzero(np.any(pert.xy != base.xy, axis=1))
        targets = {g.obj for g in base.goals}
        assert targets & set(moved)
        for g in base.goals:
            assert np.linalg.norm(pert.xy[g.obj] - base.means[g.obj]) > TRUNCATE * SPREAD + 0.02
        assert all(i in targets or base.on[i] >= 0 or i in base.on for i in moved)
    elif name == "object":
        changed = [i for i in range(k) if base.bodies[i] != pert.bodies[i]]
        assert len(changed) == 1 and changed[0] in (base.goals[0].obj, base.goals[0].receptacle)
        assert pert.names == base.names
    elif name == "task":
        assert pert.goals != base.goals and pert.instruction != task.instruction
    elif name == "environment":
        assert pert.style != base.style
        assert pert.names[:k] == base.names and np.array_equal(pert.xy[:k], base.xy)
        assert len(pert.names) == k + 2 or pert.suite != "object"  # two extra distractors at magnitude 1


def test_language_and_task_rollouts():
    """A paraphrase changes the instruction only; a new task is solvable in the familiar scene."""
    a = generate_episode("goal", 0, seed=9, size=32)
    b = generate_episode("goal", 0, seed=9, size=32, perturb="language")
    assert b.instruction != a.instruction and a.agentview.tobytes() == b.agentview.tobytes()
    c = generate_episode("spatial", 2, seed=9, size=32, perturb="task")
    assert c.meta["success"] and c.gt.target_index != 0
    assert c.instruction != SUITES["spatial"][2].instruction


def test_env_api_closed_loop():
    env = TabletopEnv("long", 0, size=32, wrist=True)
    obs = env.reset(0)
    assert set(obs) == {"agentview", "wrist", "state", "instruction"}
    assert obs["agentview"].shape == (32, 32, 3) and obs["state"].dtype == np.float32
    with pytest.raises(UserError):
        env.step(np.zeros(3))
    obs2, reward, term, trunc, info = env.step(np.array([0.5, 0, 0, 0, 0, 0, -1.0]))
    assert obs2["state"][0] == pytest.approx(obs["state"][0] + 0.025)
    assert reward == 0.0 and not term and not trunc and info["stages_done"] == 0
    with pytest.raises(UserError):
        TabletopEnv("object", 10)
    with pytest.raises(UserError):
        TabletopEnv("libero_90", 0)


def test_expert_varies_per_episode_on_the_same_scene():
    runs = []
    for expert_seed in (0, 1):
        env = TabletopEnv("object", 7, size=32)
        env.reset(3)
        expert, actions = ScriptedExpert(env.scene, expert_seed), []
        for _ in range(400):
            actions.append(expert.act(env.world))
            _, _, term, trunc, _ = env.step(actions[-1])
            if term or trunc:
                break
        assert term
        runs.append(np.stack(actions))
    assert len(runs[0]) != len(runs[1]) or not np.array_equal(runs[0], runs[1])


def test_gripper_is_drawn_at_its_pose_and_opening():
    from predroute.data.tabletop.render import GRIPPER_ID
    env = TabletopEnv("spatial", 0, size=96)
    env.reset(0)
    w = env.world
    counts, rows = [], []
    for opening, z in ((1.0, 0.25), (0.0, 0.25), (1.0, 0.15)):
        w.opening, w.eef = opening, np.array([0.0, 0.0, z])
        _, ids = env.renderer.render(w)
        r, c = np.nonzero(ids == GRIPPER_ID)
        tips = c[r >= r.max() - 2]  # the fingertips: the lowest rows of the gripper
        counts.append(np.ptp(tips))
        rows.append(r.max())
    assert counts[0] > counts[1] + 3  # open fingertips are further apart than closed ones
    assert rows[2] > rows[0] + 3  # lower in the world is lower in the image


def test_dart_noise_moves_the_arm_off_the_recorded_actions_and_the_expert_still_succeeds():
    from predroute.data.tabletop.world import MAX_DELTA

    clean = generate_episode("object", 2, seed=5, size=32)
    noisy = generate_episode("object", 2, seed=5, size=32, action_noise=0.1)
    again = generate_episode("object", 2, seed=5, size=32, action_noise=0.1)
    assert np.array_equal(noisy.actions, again.actions) and np.array_equal(noisy.state, again.state)  # seeded
    assert clean.meta["success"] and noisy.meta["success"] and noisy.meta["action_noise"] == 0.1

    def residual(ep):  # executed minus recorded translation, metres per step
        return np.diff(ep.state[:, :3], axis=0) - ep.actions[:-1, :3] * MAX_DELTA
    assert np.abs(residual(clean)).max() < 1e-6  # clean: the arm does what the labels say
    r = residual(noisy)
    assert 0.7 * 0.1 * MAX_DELTA < np.median(np.abs(r)) / 0.6745 < 1.3 * 0.1 * MAX_DELTA  # robust std
    assert np.abs(noisy.actions[:, :3]).max() <= 1.0 and set(np.unique(noisy.actions[:, 6])) <= {-1.0, 1.0}


def test_dart_noise_must_be_a_finite_non_negative_number():
    with pytest.raises(UserError, match="action_noise"):
        generate_episode("object", 0, seed=0, size=32, action_noise=-0.1)
