"""Frozen ridge probes (Appendix B.3): ridge, R^2, partitions, and planted signals vs noise."""

import numpy as np
import pytest
import torch
from sklearn.linear_model import Ridge

from predroute.data.clips import spatial_split
from predroute.data.schema import Episode, GroundTruth
from predroute.diagnostics.probes import (
    PROBES,
    ProbeConfig,
    episode_partitions,
    extract_streams,
    probe_bank,
    probe_design,
    probe_targets,
    r2_score,
    ridge_fit,
    ridge_predict,
    run_probes,
    token_at,
    token_centers,
)

# ----------------------------------------------------------------------------- ridge and R^2


@pytest.mark.parametrize("n,d", [(40, 120), (150, 20)])
def test_dual_and_primal_ridge_agree_and_match_sklearn(n, d):
    rng = np.random.default_rng(0)
    X = rng.normal(size=(n, d)) + 3.0
    Y = X @ rng.normal(size=(d, 3)) + rng.normal(size=(n, 3)) + 1.5
    Wd, bd = ridge_fit(X, Y, 10.0, form="dual")
    Wp, bp = ridge_fit(X, Y, 10.0, form="primal")
    ref = Ridge(alpha=10.0, fit_intercept=True, solver="cholesky").fit(X, Y)
    np.testing.assert_allclose(Wd.numpy(), Wp.numpy(), atol=1e-8)
    np.testing.assert_allclose(Wd.numpy(), ref.coef_.T, atol=1e-8)
    np.testing.assert_allclose(bd.numpy(), ref.intercept_, atol=1e-8)
    np.testing.assert_allclose(bp.numpy(), ref.intercept_, atol=1e-8)
    np.testing.assert_allclose(ridge_predict(X, Wd, bd).numpy(), ref.predict(X), atol=1e-8)


def test_r2_is_relative_to_the_training_mean():
    rng = np.random.default_rng(1)
    y = rng.normal(size=(50, 2)) + np.array([2.0, -1.0])
    pred = y + rng.normal(scale=0.5, size=y.shape)
    train_mean = np.array([0.0, 0.0])
    expected = 1 - ((y - pred) ** 2).sum() / ((y - train_mean) ** 2).sum()
    assert r2_score(y, pred, train_mean) == pytest.approx(expected, rel=1e-12)
    # Against the test mean the same predictions would score lower: R^2 is not the test-set R^2.
    test_r2 = 1 - ((y - pred) ** 2).sum() / ((y - y.mean(0)) ** 2).sum()
    assert r2_score(y, pred, train_mean) > test_r2 + 0.1
    # Predicting the training mean scores 0; predicting the test mean scores 0 only against itself.
    assert r2_score(y, np.broadcast_to(train_mean, y.shape), train_mean) == pytest.approx(0.0, abs=1e-12)
    assert r2_score(y, np.broadcast_to(y.mean(0), y.shape), y.mean(0)) == pytest.approx(0.0, abs=1e-12)


def test_token_geometry_helpers():
    assert token_at(np.array([[0.0, 0.0], [0.99, 0.99], [0.5, 0.126], [1.0, 1.0]]), 8).tolist() == [0, 63, 33, 63]
    c = token_centers(8)
    assert c.shape == (64, 2) and np.allclose(c[9], [1.5 / 8, 1.5 / 8])
    assert (token_at(c, 8) == np.arange(64)).all()


# ----------------------------------------------------------------------------- a synthetic world

SIZE, GRID, HORIZON, K, NAMES = 32, 8, 4, 3, ["bowl", "cup", "ketchup", "milk", "soup"]


def _episode(task: int, seed: int, target_name: str, T: int = 20) -> Episode:
    """Three objects, each in its own band of patch rows, moving horizontally (one stationary half the
    time); frame pixel (0, 0) carries (episode seed, t) for the lookup encoder below."""
    rng = np.random.default_rng(seed)
    centers = np.zeros((T, K, 2), np.float32)
    for k in range(K):
        v = 0.0 if (k == 2 and seed % 2) else rng.choice([-1, 1]) * rng.uniform(0.4, 1.0)
        col0 = rng.uniform(1, 31 - abs(v) * T) + (abs(v) * T if v < 0 else 0)
        centers[:, k, 0] = rng.uniform(k * 11 + 1, k * 11 + 8)  # patch rows 0-1, 3-4, 5-7
        centers[:, k, 1] = col0 + v * np.arange(T)
    frames = np.zeros((T, SIZE, SIZE, 3), np.uint8)
    frames[:, 0, 0, 0], frames[:, 0, 0, 1] = seed, np.arange(T)
    target = int(rng.integers(K))
    names = [n for n in rng.permutation(NAMES) if n != target_name][: K - 1]
    names.insert(target, target_name)
    gt = GroundTruth(object_centers_px=centers, object_names=names, target_index=target,
                     eef_px=np.zeros((T, 2), np.float32), visible=np.ones((T, K), bool))
    actions = rng.uniform(-1, 1, size=(T, 7)).astype(np.float32)
    return Episode(agentview=frames, actions=actions, instruction=f"task {task}", task_id=task, suite="object",
                   gt=gt, meta={"seed": seed})


def _world(n_tasks=4, per_task=8):
    """Every task's episodes cycle through four target identities, so each identity is seen in fitting."""
    return [_episode(task, 10 * task + i, NAMES[i % 4]) for task in range(n_tasks) for i in range(per_task)]


class _LookupEncoder:
    """Features are a fixed random isometry of a planted latent per token (or pure noise):
    [object centers, action chunk, this patch's object displacement, the target's one-hot identity at
    its patch, the vectors from this token to each object], all of which the probes should recover."""

    def __init__(self, episodes, noise_visual=False, dim=64, seed=0):
        rng = np.random.default_rng(seed)
        self.by_seed = {ep.meta["seed"]: ep for ep in episodes}
        latent_dim = 2 * K + 7 * HORIZON + 2 + len(NAMES) + 2 * K
        # orthonormal rows: a latent direction never seen in fitting maps outside the fitted span
        # scaled so that, like LayerNorm-ed tokens, features are O(1) per dimension
        self.proj = 10.0 * np.linalg.qr(rng.normal(size=(dim, latent_dim)))[0].T
        self.noise_visual, self.rng, self.dim = noise_visual, np.random.default_rng(seed + 1), dim

    def _latent(self, ep, t):
        gt, size = ep.gt, float(SIZE)
        c = gt.object_centers_px[t] / size
        z = np.zeros((GRID * GRID, self.proj.shape[0]))
        z[:, : 2 * K] = c.reshape(-1)
        z[:, 2 * K : 2 * K + 7 * HORIZON] = ep.actions[t : t + HORIZON].reshape(-1)
        o = 2 * K + 7 * HORIZON
        for k in range(K):
            z[token_at(c[k], GRID), o : o + 2] = (gt.object_centers_px[t + HORIZON, k] - gt.object_centers_px[t, k]) / size
        z[token_at(c[gt.target_index], GRID), o + 2 + NAMES.index(gt.object_names[gt.target_index])] = 1.0
        z[:, o + 2 + len(NAMES):] = (c[None] - token_centers(GRID)[:, None]).reshape(GRID * GRID, -1)
        return z

    def encode(self, images):
        images = np.asarray(images)
        planted = np.stack([self._latent(self.by_seed[int(im[0, 0, 0])], int(im[0, 0, 1])) @ self.proj
                            for im in images])
        planted += 1e-3 * self.rng.normal(size=planted.shape)
        noise = self.rng.normal(size=planted.shape)
        visual = noise if self.noise_visual else planted
        return {"visual": torch.tensor(visual, dtype=torch.float32),
                "special": torch.tensor(noise if not self.noise_visual else planted, dtype=torch.float32)}


CONFIG = ProbeConfig(horizon=HORIZON, n_clips=2000, seed=0, batch_size=32)


@pytest.fixture(scope="module")
def world():
    return _world()


@pytest.fixture(scope="module")
def planted_results(world):
    return run_probes(_LookupEncoder(world), world, episode_ids=range(len(world)), config=CONFIG)


def test_every_probe_recovers_a_planted_linear_signal(planted_results):
    visual = planted_results["streams"]["visual"]
    assert set(visual) == set(PROBES)
    for name in PROBES:
        for split in ("near", "tail"):
            value = visual[name][split]
            assert value > 0.9, (name, split, value)
    assert visual["identity"]["metric"] == "accuracy" and visual["position"]["metric"] == "r2"
    assert planted_results["n_partitions"] == 5 and planted_results["n_clips"] == 32 * (20 - HORIZON)


def test_every_probe_fails_on_noise(planted_results):
    noise = planted_results["streams"]["special"]  # the special stream of this encoder is pure noise
    for name in PROBES:
        for split in ("near", "tail"):
            value = noise[name][split]
            limit = 0.5 if name == "identity" else 0.05  # 4 balanced target classes: chance is 0.25
            assert value < limit, (name, split, value)


def test_noise_visual_stream_fails_and_planted_special_stream_recovers(world):
    out = run_probes(_LookupEncoder(world, noise_visual=True), world, episode_ids=range(len(world)),
                     config=CONFIG, probes=("position", "action"))
    assert out["streams"]["visual"]["action"]["tail"] < 0.05
    assert out["streams"]["special"]["action"]["tail"] > 0.9


def test_probes_fit_on_near_center_training_episodes_only(planted_results, world):
    near = spatial_split(world)
    parts = episode_partitions(world, np.arange(len(world)), 5, 0.25, seed=CONFIG.seed)
    clips_per_episode = 20 - HORIZON
    for held, got in zip(parts, planted_results["streams"]["visual"]["position"]["partitions"], strict=True):
        train = np.setdiff1d(np.arange(len(world)), held)
        assert got["n_fit"] == clips_per_episode * near[train].sum()
        assert got["n_near"] == clips_per_episode * near[held].sum()
        assert got["n_tail"] == clips_per_episode * (~near[held]).sum()


def test_partitions_are_task_stratified_and_disjoint_by_episode(world):
    ids = np.arange(len(world))
    parts = episode_partitions(world, ids, n_partitions=5, held_out_fraction=0.25, seed=0)
    assert len(parts) == 5
    tasks = np.array([ep.task_id for ep in world])
    for held in parts:
        train = np.setdiff1d(ids, held)
        assert len(np.intersect1d(train, held)) == 0 and len(train) + len(held) == len(ids)
        assert sorted(tasks[held].tolist()) == [0, 0, 1, 1, 2, 2, 3, 3]  # a quarter (2 of 8) of each task
    assert len({tuple(p) for p in parts}) == 4  # 2 x 5 > 8 episodes per task: the 5th fold wraps round
    assert set(np.concatenate(parts[:4])) == set(ids)  # the folds rotate through every episode
    again = episode_partitions(world, ids, 5, 0.25, seed=0)
    assert all(np.array_equal(a, b) for a, b in zip(parts, again, strict=True))


def test_bank_is_a_seeded_sample_of_the_given_episodes(world):
    bank = probe_bank(world, [0, 1, 2, 3], HORIZON, n_clips=20, seed=0)
    assert len(bank) == 20 and set(bank[:, 0]) <= {0, 1, 2, 3}
    assert (bank[:, 1] + HORIZON < 20).all()
    assert np.array_equal(bank, probe_bank(world, [0, 1, 2, 3], HORIZON, n_clips=20, seed=0))
    assert len(probe_bank(world, [0], HORIZON, n_clips=2000)) == 20 - HORIZON


def test_displacement_probe_reads_only_objects_moving_more_than_a_quarter_patch(world):
    starts = probe_bank(world, range(len(world)), HORIZON, n_clips=2000)
    tg = probe_targets(world, starts, HORIZON)
    feats = extract_streams(_LookupEncoder(world), world, starts)["visual"]
    X, Y, clip = probe_design("displacement", feats, tg)
    moved_px = np.linalg.norm(tg.displacement * SIZE, axis=-1)  # (n, K) pixels over h
    assert len(X) == (moved_px > 0.25 * SIZE / GRID).sum() < moved_px.size  # stationary objects dropped
    assert (np.linalg.norm(Y.numpy() * SIZE, axis=1) > 0.25 * SIZE / GRID).all()
    assert X.shape[1] == feats.shape[2] and len(clip) == len(X)


def test_partitions_hold_out_a_quarter_even_with_one_episode_per_task(world):
    ids = np.arange(0, len(world), 8)  # the first episode of each of the four tasks
    parts = episode_partitions(world, ids, n_partitions=5, held_out_fraction=0.25, seed=0)
    for held in parts:
        assert len(held) == 1 and set(held) <= set(ids)  # a quarter of four episodes
    assert set(np.concatenate(parts)) == set(ids)


def test_partitions_of_two_episodes_per_task_hold_out_a_quarter_not_half(world):
    ids = np.concatenate([np.arange(8 * t, 8 * t + 2) for t in range(4)])  # 2 episodes of each task
    parts = episode_partitions(world, ids, n_partitions=5, held_out_fraction=0.25, seed=0)
    tasks = np.array([ep.task_id for ep in world])
    for held in parts:
        assert len(held) == 2 and len(set(tasks[held])) == 2  # two episodes of two different tasks
    assert set(np.concatenate(parts[:4])) == set(ids)
