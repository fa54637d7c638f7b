"""benchmarks/policy_open_loop.py scores a policy on "train" episodes by regenerating them from the
data cache's own seeds: that mapping must reproduce the demonstrations the policy trained on."""

import importlib.util
from pathlib import Path

import numpy as np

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
