"""Clip starts, the episode split, the near-center / spatial-tail split and the clip sampler."""

from __future__ import annotations

import numpy as np
import pytest

from predroute.data.clips import (
    ClipSampler,
    clip_starts,
    episode_split,
    spatial_split,
    target_distances,
    target_initial_positions,
)
from predroute.data.schema import Episode, GroundTruth
from predroute.errors import GroundTruthUnavailable, UserError


def coded_episode(index: int, T: int, task_id: int = 0, target_xy=(0.0, 0.0), world: bool = True) -> Episode:
    """Frames that encode (episode, t) in their pixels, so a sampled pair names its own clip."""
    frames = np.zeros((T, 4, 4, 3), np.uint8)
    frames[..., 0] = index
    frames[..., 1] = np.arange(T)[:, None, None]
    K, target = 2, 1
    object_pos = np.zeros((T, K, 3), np.float32)
    object_pos[:, target, :2] = target_xy
    centers = np.zeros((T, K, 2), np.float32)
    centers[:, target] = np.array(target_xy) * 10  # pixels, for the fallback
    gt = GroundTruth(object_centers_px=centers, object_names=["bowl", "plate"], target_index=target,
                     eef_px=np.zeros((T, 2), np.float32), object_pos=object_pos if world else None)
    return Episode(agentview=frames, actions=np.zeros((T, 7), np.float32), instruction=f"task {task_id}",
                   task_id=task_id, suite="spatial", gt=gt)


def test_clip_starts_are_every_valid_start():
    lengths = [5, 30, 26, 24, 25]
    episodes = [coded_episode(i, T) for i, T in enumerate(lengths)]
    clips = clip_starts(episodes, horizon=24)
    brute = {(i, t) for i, T in enumerate(lengths) for t in range(T) if t + 24 < T}
    assert clips.dtype == np.int64 and clips.shape == (len(brute), 2)
    assert {tuple(r) for r in clips.tolist()} == brute == {(1, t) for t in range(6)} | {(2, 0), (2, 1), (4, 0)}
    sub = clip_starts(episodes, horizon=24, episode_ids=[2, 1])
    assert sorted(map(tuple, sub.tolist())) == sorted((i, t) for i, t in brute if i in (1, 2))
    with pytest.raises(UserError, match="out of range"):
        clip_starts(episodes, 24, episode_ids=[7])


def test_episode_split_holds_out_one_in_ten_balanced_over_tasks():
    train, val = episode_split(500)
    assert len(train) == 450 and len(val) == 50
    assert np.intersect1d(train, val).size == 0 and np.union1d(train, val).tolist() == list(range(500))
    assert np.bincount(val // 10, minlength=50).tolist() == [1] * 50  # one in every block of ten
    assert np.bincount(val % 10).tolist() == [5] * 10  # generate's order, task = i % 10
    assert np.bincount(val // 50).tolist() == [5] * 10  # LIBERO's order, 50 demos per task file
    tasks = np.array([0] * 30 + [1] * 7 + [2] * 13)
    np.random.default_rng(0).shuffle(tasks)
    _, val_t = episode_split(50, task_ids=tasks)
    assert np.bincount(tasks[val_t]).tolist() == [3, 1, 2]
    np.testing.assert_array_equal(episode_split(500)[1], val)  # deterministic
    episodes = [coded_episode(i, 30) for i in range(20)]
    tr, va = episode_split(20)
    train_clips, val_clips = clip_starts(episodes, 24, tr), clip_starts(episodes, 24, va)
    assert set(train_clips[:, 0]).isdisjoint(val_clips[:, 0]) and len(train_clips) + len(val_clips) == 20 * 6


def test_spatial_split_is_a_median_split_within_each_task():
    rng = np.random.default_rng(0)
    # task 0 tight around (0, 0), task 1 spread widely around (5, 5): a pooled median would put all of
    # task 1 in the tail and all of task 0 near the centre
    xy = [(0, rng.normal(0, 0.01, 2)) for _ in range(10)] + [(1, 5 + rng.normal(0, 1.0, 2)) for _ in range(10)]
    episodes = [coded_episode(i, 30, task, tuple(p)) for i, (task, p) in enumerate(xy)]
    near = spatial_split(episodes)
    tasks = np.array([t for t, _ in xy])
    assert near.dtype == bool and near[tasks == 0].sum() == 5 and near[tasks == 1].sum() == 5
    dist, means = target_distances(episodes)
    pts = np.array([p for _, p in xy])
    np.testing.assert_allclose(means[("spatial", 1)], pts[10:].mean(axis=0))
    np.testing.assert_allclose(dist[12], np.linalg.norm(pts[12] - pts[10:].mean(axis=0)))
    for task in (0, 1):  # every near-center episode is closer than every tail episode of its task
        d = dist[tasks == task]
        assert d[near[tasks == task]].max() < d[~near[tasks == task]].min()
    odd = episodes[:7]  # with an odd count the median episode counts as near-center
    assert spatial_split(odd).sum() == 4


def test_spatial_split_falls_back_to_pixels_and_needs_gt():
    episodes = [coded_episode(i, 30, 0, (float(i), 0.0), world=False) for i in range(4)]
    pos, unit = target_initial_positions(episodes)
    assert unit == "px" and pos[:, 0].tolist() == [0.0, 10.0, 20.0, 30.0]
    assert spatial_split(episodes).tolist() == [False, True, True, False]
    episodes[2].gt = None
    with pytest.raises(GroundTruthUnavailable, match="episode 2 .* ground truth"):
        spatial_split(episodes)


def make_sampler(seed: int = 0, episode_ids=(0, 1, 2)) -> ClipSampler:
    episodes = [coded_episode(i, T) for i, T in enumerate([10, 7, 12, 9])]
    return ClipSampler(episodes, horizon=4, episode_ids=list(episode_ids), seed=seed)


def test_sampler_pairs_are_clips_and_epochs_cover_every_clip():
    sampler = make_sampler()
    n = len(sampler.clips)
    assert n == 6 + 3 + 8
    now, future = sampler.sample(5)
    assert now.dtype == future.dtype == np.uint8 and now.shape == (5, 4, 4, 3)
    np.testing.assert_array_equal(future[..., 1], now[..., 1] + 4)  # frame t + h of the same episode
    np.testing.assert_array_equal(future[..., 0], now[..., 0])
    assert 3 not in now[..., 0]  # episode 3 is not among episode_ids
    first5 = np.stack([now[:, 0, 0, 0], now[:, 0, 0, 1]], axis=1).astype(np.int64)  # decoded from pixels
    epoch0 = np.concatenate([first5, sampler.sample_clips(n - 5)])
    epoch1 = sampler.sample_clips(n)
    everything = sorted(map(tuple, sampler.clips.tolist()))
    assert sorted(map(tuple, epoch0.tolist())) == everything  # each clip once per epoch
    assert sorted(map(tuple, epoch1.tolist())) == everything
    assert not np.array_equal(epoch0, epoch1)  # a fresh order each epoch


def test_sampler_is_deterministic_and_resumes_exactly():
    a, b = make_sampler(seed=3), make_sampler(seed=3)
    draws_a = [a.sample_clips(7) for _ in range(4)]  # crosses an epoch boundary (17 clips)
    draws_b = [b.sample_clips(7) for _ in range(4)]
    assert all(np.array_equal(x, y) for x, y in zip(draws_a, draws_b, strict=True))
    assert not np.array_equal(make_sampler(seed=4).sample_clips(17), make_sampler(seed=3).sample_clips(17))
    state = a.state_dict()
    expected = [a.sample(6) for _ in range(5)]
    resumed = make_sampler(seed=99)
    resumed.load_state_dict(state)
    for (now, fut), (now_r, fut_r) in zip(expected, [resumed.sample(6) for _ in range(5)], strict=True):
        assert now.tobytes() == now_r.tobytes() and fut.tobytes() == fut_r.tobytes()
    with pytest.raises(UserError, match="sampler state"):
        make_sampler(episode_ids=(0, 1)).load_state_dict(state)


def test_sampler_rejects_episodes_too_short():
    with pytest.raises(UserError, match="no clip of horizon"):
        ClipSampler([coded_episode(0, 4)], horizon=4, seed=0)
