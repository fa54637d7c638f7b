"""benchmarks/policy_open_loop.py scores a policy on "train" episodes by regenerating them from the
data cache's own seeds: that mapping must reproduce the demonstrations the policy trained on."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from predroute.data.hdf5 import read_episodes
from predroute.data.tabletop.env import generate_episode
from predroute.train.data import cached_tabletop

spec = importlib.util.spec_from_file_location("policy_open_loop",
                                              Path(__file__).parents[1] / "benchmarks" / "policy_open_loop.py")
open_loop = importlib.util.module_from_spec(spec)
spec.loader.exec_module(open_loop)


def test_demo_seeds_regenerate_the_cached_training_demonstrations(tmp_path, monkeypatch):
    monkeypatch.setenv("PREDROUTE_CACHE", str(tmp_path))
    cached = read_episodes(cached_tabletop("object", 20, 32, 3, wrist=True))  # 2 per task, data seed 3
    seeds = open_loop.demo_seeds(3, "object", 2, 10)
    assert len(seeds) == 20
    for (task, k), seed in list(seeds.items())[::7]:
        ref = cached[k * 10 + task]
        ep = generate_episode("object", task, seed, 32, True)
        assert ref.task_id == task and len(ep) == len(ref)
        np.testing.assert_array_equal(ep.actions.astype(np.float32), ref.actions)
        np.testing.assert_array_equal(ep.agentview, ref.agentview)
    other = generate_episode("object", 0, seeds[(0, 0)] + 1, 32, True)  # the check can fail
    assert len(other) != len(cached[0]) or not np.array_equal(other.actions.astype(np.float32), cached[0].actions)


def test_counting_expert_acts_like_the_expert_and_skip_starts_later():
    from predroute.data.tabletop.env import TabletopEnv
    from predroute.data.tabletop.expert import ScriptedExpert

    ep = generate_episode("object", 2, 77, 16, False)
    env = TabletopEnv("object", 2, 16, False)
    env.reset(77)
    expert = open_loop.SegmentExpert(env.scene, 77)
    segs = []
    for t in range(len(ep) - 1):
        a = expert.act(env.world)
        np.testing.assert_array_equal(a, ep.actions[t])  # counting changes nothing
        segs.append(expert.segment)
        env.world.step(a)
    segs = np.asarray(segs)
    first_close = int(np.flatnonzero(ep.actions[:, 6] > 0)[0])
    assert segs[0] == 1 and (np.diff(segs) >= 0).all() and segs[first_close - 1] == 3  # approach, hover, descent
    # started at the descent, a re-seeded expert moves down at once; from the start, up or sideways first
    descent = int(np.flatnonzero(segs == 3)[0])
    env.reset(77)
    for t in range(descent):
        env.world.step(ep.actions[t])
    late = ScriptedExpert(env.scene, 5, skip=2).act(env.world)
    assert late[2] < 0 and abs(late[2]) > np.abs(late[:2]).max()
    with pytest.raises(ValueError, match="skip"):
        ScriptedExpert(env.scene, 5, skip=3)


def test_expert_floor_is_zero_only_for_the_recorded_expert():
    fq = open_loop.floor_queries("object", 1, 123, 8, 8, 3)
    assert len(fq["t"]) >= 3 and set(fq["segment"]) <= {1, 2, 3} and 1 in set(fq["segment"])
    ep = generate_episode("object", 1, 123, 16, False)
    np.testing.assert_allclose(fq["recorded"], ep.actions[fq["t"][:, None] + np.arange(8)], atol=1e-6)
    err = np.linalg.norm(fq["draws"][..., :3] - fq["recorded"][:, None, :, :3], axis=-1)
    assert err.mean() > 0.01  # re-seeded experts differ from the recorded one ...
    assert not np.array_equal(fq["draws"][:, 0], fq["draws"][:, 1])  # ... and from each other

    class Replay:  # a "policy" that returns the recorded actions scores zero, so the comparison is exact
        def act(self, obs):
            return ep.actions[np.minimum(obs["t"][:, None] + np.arange(16), len(ep) - 1)]

    ts, chunks = open_loop.policy_chunks(Replay(), ep, 8, 123)
    scores = open_loop.floor_errors(ep, fq, ts, chunks)
    assert max(scores["approach"]["policy"] + scores["final"]["policy"]) < 1e-6
    assert max(scores["approach"]["lateral_policy"]) < 1e-3
    assert min(scores["approach"]["one"]) > 0


def test_aiming_error_ignores_speed_and_measures_the_sideways_miss():
    rec = np.zeros((1, 8, 3), np.float32)
    rec[0, :, 0] = 0.2  # 8 steps along +x: 80 mm
    faster = rec * 1.5  # the same aim at another speed: no aiming error, a translation error
    assert open_loop.lateral_mm(faster, rec)[0] < 1e-6
    aside = rec.copy()
    aside[0, :, 1] = 0.05  # 8 x 0.05 x 50 mm = 20 mm to the side
    np.testing.assert_allclose(open_loop.lateral_mm(aside, rec), [20.0], rtol=1e-5)
    np.testing.assert_allclose(open_loop.lateral_mm(-aside, rec), [20.0], rtol=1e-5)  # either side
