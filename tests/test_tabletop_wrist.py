"""The wrist camera's fast path (issue 13) against the reference full ray cast, its ground truth, determinism.

Tolerance of the fast path (measured on the scenes below, 282 frames: mean absolute difference 0.12 grey levels,
worst frame 0.43, at most 0.17 % of a frame's pixels off by more than 8 levels, id masks identical):
per frame, mean absolute difference <= 1 level and <= 0.5 % of pixels off by more than 8 levels (the
table is looked up in a 1 mm texel map and shadows are rounded twice), id masks agree on >= 99.9 %.
"""

from __future__ import annotations

import numpy as np
import pytest

from predroute.data.tabletop import ScriptedExpert, TabletopEnv, generate_episode
from predroute.data.tabletop import wrist as wrist_mod
from predroute.data.tabletop.render import render_full, wrist_camera
from predroute.data.tabletop.wrist import WristRenderer

SCENES = (("object", 0, None, 64), ("spatial", 1, "environment", 64), ("goal", 2, "object", 64),
          ("long", 3, None, 64), ("object", 5, "position", 64), ("goal", 7, None, 128))


def _reference(env: TabletopEnv):
    w = env.world
    return render_full(wrist_camera(w.eef, env.size), w.bodies, w.base, env.scene.style, w.eef, w.opening,
                       fingers_only=True)


def _compare(fast, ref) -> tuple[float, float, float]:
    """-> (mean absolute difference, fraction of pixels off by > 8 levels, fraction of ids that differ)."""
    diff = np.abs(fast[0].astype(int) - ref[0].astype(int))
    return diff.mean(), (diff.max(-1) > 8).mean(), (fast[1] != ref[1]).mean()


def _check(fast, ref, where) -> float:
    mad, off, ids = _compare(fast, ref)
    assert mad <= 1.0 and off <= 0.005 and ids <= 0.001, (where, mad, off, ids)
    return mad


@pytest.mark.parametrize("suite,task,perturb,size", SCENES)
def test_fast_wrist_frames_match_the_reference_raycast(suite, task, perturb, size):
    env = TabletopEnv(suite, task, size=size, wrist=True, perturb=perturb)
    env.reset(3)
    expert = ScriptedExpert(env.scene, 3)
    mads, held, fell = [], 0, 0
    for t in range(400):
        if t % 3 == 0:
            mads.append(_check((env.wrist_renderer.render(env.world)), _reference(env), (suite, t)))
            held += env.world.grasped >= 0
            fell += bool(env.world.falling.any())
        _, _, term, trunc, _ = env.step(expert.act(env.world))
        if term or trunc:
            break
    assert term and held > 3  # the cached cast of a held body was compared too
    assert np.mean(mads) <= 0.3
    assert fell or suite != "object"  # a released body falls into the basket


def test_views_off_the_table_and_from_above_match_the_reference():
    """Camera poses the expert rarely visits: the view leaves the table top (the reference table layer
    with its edge, wall and floor), or looks down from the top of the workspace; at 128 x 128."""
    env = TabletopEnv("goal", 0, size=128, wrist=True)
    env.reset(0)
    w, wr = env.world, env.wrist_renderer
    on_table = []
    for eef in ((0.45, 0.45, 0.45), (-0.45, -0.35, 0.3), (0.0, 0.1, 0.45), (0.1, 0.0, 0.12)):
        w.eef = np.array(eef)
        _check(wr.render(w), _reference(env), eef)
        o = wr.cam.pos
        on_table.append(wr._inside_table(o, -o[2] / wr.rays[2]))
    assert on_table == [False, False, True, True]


def test_wrist_ground_truth_matches_the_wrist_frames():
    """wrist_object_centers_px is the wrist camera's projection of the object centres, and a centre in view
    lands on its object in both the fast and the reference id masks (unless something is in front)."""
    env = TabletopEnv("spatial", 4, size=64, wrist=True)
    env.reset(5)
    expert = ScriptedExpert(env.scene, 5)
    hits = inview = 0
    for t in range(300):
        gt = env.ground_truth()
        w = env.world
        cam = wrist_camera(w.eef, 64)
        np.testing.assert_array_equal(gt["wrist_object_centers_px"], cam.project(w.centers())[0].astype(np.float32))
        if t % 4 == 0:
            _, ref_ids = _reference(env)
            idx = np.rint(gt["wrist_object_centers_px"]).astype(int)
            for k in np.flatnonzero(((idx >= 0) & (idx < 64)).all(1)):
                inview += 1
                fast_id, ref_id = env.wrist_ids[idx[k, 0], idx[k, 1]], ref_ids[idx[k, 0], idx[k, 1]]
                assert fast_id == ref_id, (t, k)
                hits += fast_id == k + 1
        _, _, term, trunc, _ = env.step(expert.act(w))
        if term or trunc:
            break
    assert inview > 20 and hits > 0.6 * inview


def test_wrist_frames_do_not_depend_on_cache_state():
    """Same seed, same bytes, whether or not the table maps and finger layers were cached before."""
    a = generate_episode("long", 1, seed=2, size=32, wrist=True)
    wrist_mod._table_map.cache_clear()
    wrist_mod._wrist_fingers.cache_clear()
    b = generate_episode("long", 1, seed=2, size=32, wrist=True)
    assert a.wrist.tobytes() == b.wrist.tobytes()
    env = TabletopEnv("long", 1, size=32, wrist=True)
    env.reset(2)
    fresh = WristRenderer(32, env.scene.style)  # no casts, overlays or baked shadows yet
    assert fresh.render(env.world)[0].tobytes() == a.wrist[0].tobytes()


def test_frames_rendered_together_equal_frames_rendered_alone():
    """`render_many` (the evaluator's path: the live episodes' wrist cameras in one call) gives each
    episode the bytes it gets alone, whichever episodes share the call: different suites' bodies,
    styles under `environment`, held bodies (cached casts) and off-table views mixed in one batch."""
    scenes = [("object", 0, None, 3), ("spatial", 1, "environment", 4), ("goal", 2, "object", 5),
              ("long", 3, None, 6), ("object", 5, "environment", 7)]
    envs, experts = [], []
    for suite, task, perturb, seed in scenes:
        env = TabletopEnv(suite, task, size=32, wrist=True, perturb=perturb)
        env.reset(seed)
        envs.append(env)
        experts.append(ScriptedExpert(env.scene, seed))
    alone = [WristRenderer(32, e.scene.style) for e in envs]
    together = [WristRenderer(32, e.scene.style) for e in envs]
    pairs = held = 0
    for step in range(160):
        live = [i for i, e in enumerate(envs) if e.t < e.max_steps and not e.world.success()]
        if step % 3 == 0 and live:
            subset = live if step % 2 == 0 else live[::2]  # batches of varying composition
            shots = wrist_mod.render_many([together[i] for i in subset], [envs[i].world for i in subset])
            for i, (rgb, ids) in zip(subset, shots, strict=True):
                ref = alone[i].render(envs[i].world)
                assert rgb.tobytes() == ref[0].tobytes() and ids.tobytes() == ref[1].tobytes(), (i, step)
                pairs += 1
                held += envs[i].world.grasped is not None
        for i in live:
            envs[i].step(experts[i].act(envs[i].world))
    assert pairs > 100 and held > 10
