"""predroute.stats: aggregation (Appendix D.2), sign test, bootstraps, correlation, readouts (E.4)."""

import math

import numpy as np
import pytest
import scipy.stats
from sklearn.linear_model import Ridge

from predroute.errors import UserError
from predroute.stats import (
    aggregate_suites,
    block_bootstrap_ci,
    bootstrap_ci,
    compare_streams,
    episode_folds,
    future_pairs,
    grouped_cv_predictions,
    pearson_r,
    readout_score,
    seconds_to_steps,
    seed_summary,
    sign_test,
)

# Table D.2 (per-suite pi_0.5 results), baseline rows: none, language, position, object, task, environment
BASELINE_PER_SUITE = {
    "spatial": dict(none=95.7, language=94.0, position=70.0, object=69.3, task=56.7, environment=51.0),
    "object": dict(none=99.0, language=97.7, position=60.7, object=87.0, task=43.7, environment=66.0),
    "goal": dict(none=93.7, language=91.3, position=44.7, object=85.8, task=45.7, environment=58.3),
    "long": dict(none=81.0, language=61.0, position=20.0, object=47.0, task=17.0, environment=22.7),
}


# ----------------------------------------------------------------------------- aggregation

def test_aggregate_suites_reproduces_table1_baseline_row_from_table_d2():
    out = aggregate_suites(BASELINE_PER_SUITE)
    # Table 1, baseline: LIBERO 92.3, Lang 86.0, Position 48.8, Object 72.3, Task 40.8, Env 49.5, PRO 59.5, Ret 0.635
    expect = dict(none=92.3, language=86.0, position=48.8, object=72.3, task=40.8, environment=49.5, pro_mean=59.5)
    for k, v in expect.items():
        assert abs(out[k] - v) <= 0.051, (k, out[k], v)
    assert abs(out["retention"] - 0.635) < 0.0005


def test_aggregate_suites_hand_computed_retention_is_per_suite_then_averaged():
    per_suite = {
        "a": dict(none=100, language=50, position=50, object=50, task=50, environment=50),
        "b": dict(none=50, language=50, position=50, object=50, task=50, environment=0),
    }
    out = aggregate_suites(per_suite)
    assert out["none"] == 75.0 and out["environment"] == 25.0 and out["language"] == 50.0
    assert out["pro_mean"] == pytest.approx((50 + 50 + 50 + 50 + 25) / 5)
    # suite a: 50/100 = 0.5; suite b: 40/50 = 0.8 -> 0.65 (the ratio of means would be 45/75 = 0.6)
    assert out["retention"] == pytest.approx(0.65)


def test_aggregate_suites_blur_joins_the_pro_mean():
    per_suite = {"a": dict(none=80, language=60, position=60, object=60, task=60, environment=60, blur=0)}
    out = aggregate_suites(per_suite)
    assert out["blur"] == 0.0
    assert out["pro_mean"] == pytest.approx(50.0)
    assert out["retention"] == pytest.approx(50.0 / 80.0)


@pytest.mark.parametrize(
    "per_suite, fragment",
    [
        ({"a": dict(none=90, language=50, position=50, object=50, task=50)}, "environment"),
        ({"a": dict(none=90, language=50, position=50, object=50, task=50, environment=50, lang=3)}, "lang"),
        ({"a": dict(none=190, language=50, position=50, object=50, task=50, environment=50)}, "['none']"),
        ({"a": dict(none=0, language=0, position=0, object=0, task=0, environment=0)}, "retention"),
        ({}, "per_suite"),
    ],
)
def test_aggregate_suites_bad_input_names_the_field(per_suite, fragment):
    with pytest.raises(UserError, match=None) as err:
        aggregate_suites(per_suite)
    assert fragment in str(err.value)


def test_seed_summary_uses_sample_std_by_default():
    mean, std = seed_summary([1.0, 2.0, 3.0])
    assert mean == 2.0 and std == pytest.approx(1.0)
    assert seed_summary([1.0, 2.0, 3.0], ddof=0)[1] == pytest.approx(math.sqrt(2 / 3))
    with pytest.raises(UserError, match="values"):
        seed_summary([])


# ----------------------------------------------------------------------------- sign test

def test_sign_test_matches_exact_binomial_sum_and_scipy():
    for wins in range(0, 25):
        for losses in range(0, 25):
            n, k = wins + losses, min(wins, losses)
            exact = 1.0 if n == 0 else min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)
            p = sign_test(wins, losses)
            assert p == pytest.approx(exact, rel=1e-12, abs=0)
            if n:
                assert p == pytest.approx(scipy.stats.binomtest(wins, n, 0.5).pvalue, rel=1e-9)


def test_sign_test_reproduces_the_paper_values():
    assert round(sign_test(11, 0), 3) == 0.001  # vision vs baseline over 21 OOD blocks
    assert round(sign_test(11, 2), 3) == 0.022  # vision vs special M=16
    assert sign_test(0, 11) == sign_test(11, 0)


@pytest.mark.parametrize("wins, losses", [(-1, 3), (2.5, 1), (True, 2)])
def test_sign_test_rejects_bad_counts(wins, losses):
    with pytest.raises(UserError):
        sign_test(wins, losses)


# ----------------------------------------------------------------------------- bootstraps

def test_block_bootstrap_covers_the_true_mean_at_about_nominal_rate():
    rng = np.random.default_rng(1)
    hits = 0
    for rep in range(200):
        # blocks of three Bernoulli trials with a block-level success rate: scores in {0, 1/3, 2/3, 1}
        p = rng.beta(3, 2, size=25)
        scores = rng.binomial(3, p) / 3
        ci = block_bootstrap_ci(scores, n_boot=1000, seed=rep)
        hits += ci.low <= 0.6 <= ci.high
    assert 0.88 <= hits / 200 <= 0.99


def test_episode_bootstrap_with_groups_covers_and_is_wider_than_row_resampling():
    rng = np.random.default_rng(2)
    hits, wider = 0, 0
    for rep in range(200):
        groups = np.repeat(np.arange(20), 8)
        values = rng.normal(size=20)[groups] + 0.3 * rng.normal(size=groups.size)  # true mean 0
        ci = bootstrap_ci(values, groups=groups, n_boot=300, seed=rep)
        naive = bootstrap_ci(values, n_boot=300, seed=rep)
        hits += ci.low <= 0.0 <= ci.high
        wider += (ci.high - ci.low) > (naive.high - naive.low)
    assert 0.88 <= hits / 200 <= 0.99
    assert wider >= 190  # correlated rows within an episode are not independent evidence


def test_block_bootstrap_two_dimensional_is_paired_and_matches_columns():
    rng = np.random.default_rng(3)
    scores = rng.random((12, 3))
    joint = block_bootstrap_ci(scores, n_boot=500, seed=4)
    for k in range(3):
        assert tuple(joint[k]) == pytest.approx(tuple(block_bootstrap_ci(scores[:, k], n_boot=500, seed=4)))
    assert block_bootstrap_ci(scores[:, 0], n_boot=500, seed=4).estimate == pytest.approx(scores[:, 0].mean())


@pytest.mark.parametrize("kwargs, name", [({"n_boot": 0}, "n_boot"), ({"alpha": 1.5}, "alpha")])
def test_bootstrap_rejects_bad_arguments(kwargs, name):
    with pytest.raises(UserError, match=name):
        block_bootstrap_ci([0.5, 1.0], **kwargs)
    with pytest.raises(UserError, match="block_scores"):
        block_bootstrap_ci([])
    with pytest.raises(UserError, match="groups"):
        bootstrap_ci([1.0, 2.0], groups=[0])


# ----------------------------------------------------------------------------- correlation

def test_pearson_r_matches_scipy_including_fisher_interval():
    rng = np.random.default_rng(5)
    x = rng.normal(size=12)
    y = 0.8 * x + 0.5 * rng.normal(size=12)
    ours = pearson_r(x, y)
    ref = scipy.stats.pearsonr(x, y)
    lo, hi = ref.confidence_interval(0.95)
    assert ours.r == pytest.approx(ref.statistic, rel=1e-10)
    assert (ours.low, ours.high) == pytest.approx((lo, hi), rel=1e-8)
    assert ours.n == 12
    with pytest.raises(UserError, match="x"):
        pearson_r([1, 2, 3], [1, 2, 4])
    with pytest.raises(UserError, match="constant"):
        pearson_r([1, 1, 1, 1], [1, 2, 3, 4])


# ----------------------------------------------------------------------------- readouts (Appendix E.4)

def test_future_pairs_aligns_features_at_t_with_targets_at_t_plus_h():
    feats = [np.arange(10, dtype=float)[:, None] * np.ones((1, 3)), np.arange(4, dtype=float)[:, None]]
    targets = [np.arange(10, dtype=float) * 10, np.arange(4, dtype=float) * 10]
    X, Y, g, t = future_pairs(feats[:1], targets[:1], horizon=3)
    assert X.shape == (7, 3) and Y.shape == (7, 1)
    assert np.array_equal(Y[:, 0], (X[:, 0] + 3) * 10)
    _, Yc, _, _ = future_pairs(feats[:1], targets[:1], horizon=3, mode="change")
    assert np.all(Yc == 30.0)
    # token streams (T, L, D) are average-pooled; an episode shorter than h gives no rows
    tok = [np.stack([np.zeros((6, 2)), 2 * np.ones((6, 2))], axis=1)]
    Xp, _, _, _ = future_pairs(tok, [np.zeros(6)], horizon=1)
    assert np.all(Xp == 1.0)
    _, _, g, _ = future_pairs([np.zeros((10, 1)), np.zeros((2, 1))], [np.zeros(10), np.zeros(2)], horizon=5)
    assert set(g.tolist()) == {0}
    assert seconds_to_steps(0.8, 30) == 24


def test_episode_folds_keep_episodes_whole_and_spread_strata():
    groups = np.repeat(np.arange(20), 5)
    strata = np.repeat(np.arange(20) % 4, 5)
    folds = episode_folds(groups, n_folds=5, seed=0, strata=strata)
    for g in range(20):
        assert len(set(folds[groups == g])) == 1
    for s in range(4):  # each task's five episodes land in five different folds
        assert len(set(folds[strata == s])) == 5
    with pytest.raises(UserError, match="n_folds"):
        episode_folds(groups, n_folds=50)


def test_grouped_cv_matches_sklearn_ridge_per_fold_including_dual_form():
    rng = np.random.default_rng(6)
    groups = np.repeat(np.arange(6), 5)
    for d in (4, 80):  # primal (n > d) and dual (n < d) forms
        X = rng.normal(size=(30, d))
        Y = X[:, :2] @ rng.normal(size=(2, 3)) + 0.1 * rng.normal(size=(30, 3))
        cv = grouped_cv_predictions(X, Y, groups, alpha=2.0, n_folds=3, seed=0)
        folds = episode_folds(groups, 3, seed=0)
        for k in range(3):
            te = folds == k
            ref = Ridge(alpha=2.0).fit(X[~te], Y[~te]).predict(X[te])
            assert np.allclose(cv.y_pred[te], ref, atol=1e-8)


def test_compare_streams_camera_beats_language_with_resolved_gap():
    rng = np.random.default_rng(7)
    h, T, d = 5, 30, 6
    direction = rng.normal(size=d)
    cams, langs, grips = [], [], []
    for _ in range(24):
        g = np.cumsum(rng.normal(size=T + h))
        cam = rng.normal(scale=0.3, size=(T, 4, d)) + (g[h:, None] * direction)[:, None, :]
        cams.append(cam)
        langs.append(rng.normal(size=(T, 3, d)))
        grips.append(g[:T])
    # camera tokens at t encode the width at t + h: read the future target h steps ahead
    Xc, Y, groups, _ = future_pairs(cams, grips, horizon=h)
    Xl, _, _, _ = future_pairs(langs, grips, horizon=h)
    out = compare_streams({"camera": Xc, "language": Xl}, Y, groups, alpha=1.0, n_folds=4,
                          reference="language", n_boot=300)
    assert out["camera"]["score"] > 0.8 and out["language"]["score"] < 0.1
    assert out["camera"]["low"] <= out["camera"]["score"] <= out["camera"]["high"]
    assert out["camera"]["gap_low"] > 0  # resolved
    assert "gap" not in out["language"]


def test_grouped_cv_does_not_reward_memorising_episodes():
    # each episode has its own constant offset in features and target: an ungrouped split would let
    # a readout recognise the episode; grouped folds must not
    rng = np.random.default_rng(8)
    groups = np.repeat(np.arange(30), 10)
    ep_code = rng.normal(size=(30, 40))  # more dimensions than episodes: linearly memorisable
    X = ep_code[groups] + 0.05 * rng.normal(size=(300, 40))
    Y = rng.normal(size=30)[groups]
    grouped = grouped_cv_predictions(X, Y, groups, alpha=0.1, n_folds=5)
    rows = grouped_cv_predictions(X, Y, np.arange(300), alpha=0.1, n_folds=5)  # rows as "episodes"
    assert readout_score(grouped) < 0.2
    assert readout_score(rows) > 0.8


def test_readout_error_metric_is_mean_euclidean_distance():
    rng = np.random.default_rng(9)
    groups = np.repeat(np.arange(8), 4)
    X = rng.normal(size=(32, 3))
    Y = rng.normal(size=(32, 2))
    cv = grouped_cv_predictions(X, Y, groups, alpha=1.0, n_folds=4)
    assert readout_score(cv, metric="error") == pytest.approx(np.linalg.norm(cv.y_true - cv.y_pred, axis=1).mean())
    with pytest.raises(UserError, match="metric"):
        readout_score(cv, metric="mse")


def test_episode_bootstrap_fast_mean_equals_general_statistic_path():
    rng = np.random.default_rng(10)
    groups = rng.integers(0, 9, size=60)
    values = rng.normal(size=60)
    fast = bootstrap_ci(values, groups=groups, n_boot=200, seed=3)
    general = bootstrap_ci(values, groups=groups, statistic=lambda v: float(np.mean(v)), n_boot=200, seed=3)
    assert tuple(fast) == pytest.approx(tuple(general), rel=1e-12)


def test_every_table_cell_uses_the_sample_std_and_shows_a_missing_seed():
    from predroute.stats.aggregate import format_cell, seed_cell

    cell = seed_cell([0.4, None, 0.6])
    assert cell["mean"] == pytest.approx(0.5) and cell["std"] == pytest.approx(0.1 * math.sqrt(2))
    assert cell["seeds"] == [0.4, None, 0.6]
    assert format_cell(cell, 100, 1) == "50.0 ± 14.1"
    assert format_cell(seed_cell([0.25]), 100, 1) == "25.0"  # one seed: no std
    assert format_cell(seed_cell([float("nan")])) == "--"
