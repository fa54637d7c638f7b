"""Diagnostics of VLA policies (issue 15, Appendix D.3-D.4): credit through the VLA, layer probes, the association."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from predroute.diagnostics import policy_audit as pa
from predroute.diagnostics.credit import region_masks
from predroute.diagnostics.credit_cli import audit_terms
from predroute.errors import UserError
from predroute.policies.model import build_policy
from predroute.train.presets import POLICY_PRESETS

SMOKE = POLICY_PRESETS["smoke"].model  # 32 x 32 cameras, 8 x 8 patches: N = 16, depth 2


def policy(interface: str, seed: int = 0):
    return build_policy(dataclasses.replace(SMOKE, interface=interface), seed=seed).eval()


@pytest.fixture(scope="module")
def bank():
    return pa.frame_bank(size=32, suites=("object",), conditions=("none", "position"), episodes_per_task=1,
                         frames_per_episode=8, horizon=4, tasks_per_suite=5, seed=3)


def obs_batch(bank, rows=slice(0, 6)):
    n = len(bank.images[rows])
    obs = {"images": bank.images[rows], "tokens": torch.randint(2, 30, (n, SMOKE.max_lang),
                                                                 generator=torch.Generator().manual_seed(0)),
           "state": torch.zeros(n, SMOKE.state_dim), "wrist": bank.wrist[rows]}
    return obs, bank.images[rows.start + 1:rows.stop + 1]


# ----------------------------------------------------------------------------- credit


def toy_terms(local: bool):
    """acts (B, 64, D) on an 8 x 8 grid; 16 targets on a 4 x 4 grid; the loss of region r reads only the
    tokens of region r (local) or all of them equally (global)."""
    masks = region_masks(64, 4)  # (16, 64)

    def terms(obs, _future):
        acts = obs.clone().requires_grad_(True)
        per_token = (acts ** 2).sum(-1)  # (B, 64)
        loss = per_token @ masks.T if local else per_token.sum(1, keepdim=True).expand(-1, 16) / 16
        return acts, loss

    return terms


def test_the_credit_share_of_a_purely_local_toy_is_one_and_of_a_global_one_chance():
    x = torch.randn(3, 64, 5, generator=torch.Generator().manual_seed(1))
    local = audit_terms(toy_terms(True), [(x, None), (x[:1], None)], grid=4, seed=0)
    glob = audit_terms(toy_terms(False), [(x, None)], grid=4, seed=0)
    assert local["share"].shape == (4,)
    torch.testing.assert_close(local["share"], torch.ones(4, dtype=torch.float64))
    assert abs(glob["share"].mean().item() - 1 / 16) < 0.03  # gradient norms vary by token, not by region
    assert local["shuffled"].mean().item() < 0.5  # the shuffled-route reference breaks the locality


def test_vla_credit_at_the_prefix_input_and_layers(bank):
    obs, future = obs_batch(bank)
    vision = pa.policy_credit(policy("vision"), [(obs, future)], layers=[0, 1, 2])
    shares = {k: v["same_region_share"] for k, v in vision["layers"].items()}
    assert all(0.0 <= s <= 1.0 + 1e-9 for s in shares.values()) and vision["n_samples"] == 6
    # after the last block only the per-token final norm and the token-shared head remain: exactly local
    assert shares[2] == pytest.approx(1.0, abs=1e-6)
    assert shares[0] > 0.5  # the residual stream keeps the vision route mostly local at initialization
    special = pa.policy_credit(policy("special16"), [(obs, future)])  # default layers: 0 and depth - 1
    assert list(special["layers"]) == [0, 1]
    assert all(0.0 <= v["same_region_share"] < shares[0] for v in special["layers"].values())
    with pytest.raises(UserError, match="reaches no special token"):
        pa.policy_credit(policy("special16"), [(obs, future)], layers=[2])
    with pytest.raises(UserError, match="'none' policy"):
        pa.policy_credit(policy("none"), [(obs, future)])
    with pytest.raises(UserError, match="--layers"):
        pa.policy_credit(policy("vision"), [(obs, future)], layers=[5])


def test_credit_at_a_middle_layer_is_the_derivative_through_that_layer(bank):
    """The re-rooted layer-1 gradient against a finite difference that perturbs the layer-1 main tokens."""
    m = policy("special_full")
    obs, future = obs_batch(bank, slice(0, 2))
    acts, loss = m.credit_terms(**obs, future=future, layer=1)
    (grad,) = torch.autograd.grad(loss.sum(), acts)
    direction = torch.randn(acts.shape, generator=torch.Generator().manual_seed(2), dtype=acts.dtype)

    def total(eps: float) -> float:
        def tap(at, x):
            if at != 1:
                return x
            n = SMOKE.num_patches
            return torch.cat((x[:, :n] + eps * direction, x[:, n:]), dim=1)
        with torch.no_grad():
            main, _, out, kv, valid, pos = m._encode(obs["images"], obs["tokens"], obs["state"],
                                                     obs["wrist"], tap)
            return m.forecast_terms(main, future, out, kv, valid, pos[1])[0].sum().item()

    fd = (total(1e-2) - total(-1e-2)) / 2e-2
    exact = (grad * direction).sum().item()
    assert abs(exact) > 1e-4 and fd == pytest.approx(exact, rel=3e-2)  # float32: a layer-0 gradient is 9% off


def test_credit_of_a_frozen_policy_equals_that_of_a_trainable_one(bank):
    obs, future = obs_batch(bank)
    m = policy("anchored_full")
    trainable = pa.policy_credit(m, [(obs, future)], layers=[0, 1])
    for p in m.parameters():
        p.requires_grad_(False)
    assert pa.policy_credit(m, [(obs, future)], layers=[0, 1]) == trainable


def test_shuffled_target_credit_is_seeded(bank):
    obs, future = obs_batch(bank)
    m = policy("vision_shuffled")
    a, b = (pa.policy_credit(m, [(obs, future)], layers=[0], seed=4) for _ in range(2))
    assert a == b


# ----------------------------------------------------------------------------- forecast skill


def test_skill_is_one_for_the_true_residual_zero_for_the_blind_and_copy_forecasts():
    g = torch.Generator().manual_seed(5)
    r = torch.randn(40, 16, 6, generator=g) * torch.linspace(0.2, 2.0, 16)[:, None] + torch.randn(16, 6, generator=g)
    blind = r.mean(0, keepdim=True).expand_as(r)
    perfect = pa.skill_summary(pa.skill_losses(r, r))
    assert perfect["route_loss"] == 0 and perfect["skill_vs_blind"] == 1 and perfect["skill_vs_copy"] == 1
    assert perfect["skill_vs_blind_ci"] == [1.0, 1.0]
    same = pa.skill_summary(pa.skill_losses(blind, r))
    assert same["skill_vs_blind"] == pytest.approx(0.0, abs=1e-12)
    assert same["skill_vs_copy"] > 0.3  # the targets have a mean of their own: the blind forecast beats copying
    copy = pa.skill_summary(pa.skill_losses(torch.zeros_like(r), r))
    assert copy["skill_vs_copy"] == pytest.approx(0.0, abs=1e-12) and copy["skill_vs_blind"] < 0
    # the training loss's motion weights: a frame's error on its still targets counts less than on moving ones
    moving = torch.randn(40, 16, 6, generator=g) * torch.linspace(0.2, 2.0, 16)[:, None]
    worse, worst = moving.clone(), moving.clone()
    worse[:, 0] += 1.0  # the stillest target wrong by 1 everywhere ...
    worst[:, 15] += 1.0  # ... costs less than the most-moving one
    assert pa.skill_losses(worse, moving)["route"].mean() < 0.5 * pa.skill_losses(worst, moving)["route"].mean()
    half = pa.skill_summary(pa.skill_losses(blind + 0.5 * (r - blind), r))
    assert half["skill_vs_blind"] == pytest.approx(0.75, abs=1e-6)  # half the deviation: a quarter of the error
    lo, hi = half["skill_vs_blind_ci"]
    assert lo <= half["skill_vs_blind"] <= hi


def test_forecasts_score_vision_shuffled_against_its_true_targets(bank):
    obs, future = obs_batch(bank)
    shuffled = policy("vision_shuffled", seed=1)
    vision = policy("vision", seed=2)
    vision.load_state_dict(shuffled.state_dict())
    r_hat, r = shuffled.forecasts(**obs, future=future)
    torch.manual_seed(0)
    main, _, out, kv, valid, pos = shuffled._encode(obs["images"], obs["tokens"], obs["state"], obs["wrist"])
    _, permuted = shuffled.forecast_terms(main, future, out, kv, valid, pos[1])
    v_hat, v = vision.forecasts(**obs, future=future)
    assert torch.equal(r, v) and torch.equal(r_hat, v_hat)  # the unpermuted residual and the same forecast
    assert not torch.equal(permuted, r)  # training scores the permuted targets ...
    torch.testing.assert_close(permuted.sum(0), r.sum(0))  # ... the same residuals in another order
    assert sorted(permuted.norm(dim=(1, 2)).tolist()) == pytest.approx(sorted(r.norm(dim=(1, 2)).tolist()))
    special = policy("special16").forecasts(**obs, future=future)
    assert special[0].shape == special[1].shape == (6, 16, SMOKE.vision_width)
    with pytest.raises(UserError, match="'none' policy"):
        policy("none").forecasts(**obs, future=future)
    skill = pa.forecast_skill(shuffled, [(obs, future)])
    assert skill["interface"] == "vision_shuffled" and skill["n_samples"] == 6
    assert skill["route_loss"] == pytest.approx(pa.skill_losses(r_hat, r)["route"].mean())


@pytest.fixture
def cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("PREDROUTE_CACHE", str(tmp_path_factory.getbasetemp() / "policy_cache"))


def test_audit_credit_and_probes_cli_on_policy_runs(tmp_path, cache, capsys, bank):
    from predroute.cli import main
    from predroute.train.loop import train

    cfg = POLICY_PRESETS["smoke"]
    runs = {i: train(dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, interface=i), steps=2),
                     tmp_path / i) for i in ("vision", "none")}
    assert main(["audit", "credit", str(runs["vision"]), "--clips", "6", "--episodes", "2", "--layers", "0", "2",
                 "--out", str(tmp_path / "out")]) == 0
    assert "| vision |" in capsys.readouterr().out
    result = json.loads((tmp_path / "out" / "credit.json").read_text())
    assert list(result["layers"]) == ["0", "2"] and result["n_samples"] == 6
    assert result["layers"]["2"]["same_region_share"] == pytest.approx(1.0, abs=1e-6)
    assert (tmp_path / "out" / "credit.md").is_file()
    assert main(["audit", "credit", str(runs["none"])]) == 2
    assert "'none' policy" in capsys.readouterr().err
    path = pa.save_bank(bank, tmp_path / "bank.npz")
    assert main(["audit", "probes", str(runs["vision"]), str(runs["none"]), "--bank", str(path), "--layers", "0", "2",
                 "--out", str(tmp_path / "probes")]) == 0
    result = json.loads((tmp_path / "probes" / "probes.json").read_text())
    assert set(result["scores"]) == {str(runs["vision"]), str(runs["none"])} and result["n_frames"] == len(bank)
    assert set(result["scores"][str(runs["none"])]) == {"0", "2"}
    assert "object_displacement" in (tmp_path / "probes" / "probes.md").read_text()
    assert main(["audit", "probes", str(runs["vision"]), "--condition", "sideways"]) == 2
    assert main(["audit", "forecast", str(runs["vision"]), "--frames-per-suite", "3", "--episodes-per-suite", "2",
                 "--out", str(tmp_path / "forecast")]) == 0
    result = json.loads((tmp_path / "forecast" / "forecast.json").read_text())
    assert result["results"][str(runs["vision"])]["interface"] == "vision" and "commit" in json.dumps(result)
    assert "Skill vs blind" in (tmp_path / "forecast" / "forecast.md").read_text()
    assert main(["audit", "forecast", str(runs["none"])]) == 2
    assert "'none' policy" in capsys.readouterr().err


# ----------------------------------------------------------------------------- bank and probes


def test_bank_is_seeded_paired_and_round_trips(bank, tmp_path):
    assert set(bank.condition) == {"none", "position"} and sorted(set(bank.group)) == [0, 1, 2, 3, 4]
    assert bank.images.shape[1:] == (32, 32, 3) and bank.wrist.shape == bank.images.shape
    assert all(v.shape == (len(bank), 2) for v in bank.targets.values())
    again = pa.frame_bank(size=32, suites=("object",), conditions=("none", "position"), episodes_per_task=1,
                          frames_per_episode=8, horizon=4, tasks_per_suite=5, seed=3)
    assert np.array_equal(again.images, bank.images)
    # the position condition moves the target away from where the unperturbed episode has it
    first = {c: bank.targets["object_position"][(bank.condition == c) & (bank.group == 0)][0] for c in ("none", "position")}
    assert not np.allclose(first["none"], first["position"])
    back = pa.load_bank(pa.save_bank(bank, tmp_path / "bank.npz"))
    assert np.array_equal(back.images, bank.images) and np.array_equal(back.suite, bank.suite)
    assert all(np.array_equal(back.targets[k], bank.targets[k]) for k in pa.POLICY_PROBES)
    with pytest.raises(UserError, match="suite"):
        pa.frame_bank(suites=("nowhere",))
    with pytest.raises(UserError, match="perturb"):
        pa.frame_bank(conditions=("sideways",))
    strong = pa.frame_bank(size=32, suites=("object",), conditions=("position:2",), episodes_per_task=1,
                           frames_per_episode=2, horizon=4, tasks_per_suite=1, seed=3)
    assert set(strong.condition) == {"position:2"}


def test_probes_recover_a_planted_signal_at_its_layer_only(bank):
    rng = np.random.default_rng(0)
    n = len(bank)
    noise = lambda: torch.from_numpy(rng.normal(size=(n, 16, 4)))  # noqa: E731
    planted = noise()
    signal = bank.targets["object_displacement"]
    planted[:, :, :2] = torch.from_numpy(signal / signal.std())[:, None, :]  # every token, unit scale
    scores = pa.probe_scores({0: noise(), 2: planted}, bank, condition=None)
    assert scores[2]["object_displacement"] > 0.95
    assert scores[0]["object_displacement"] < 0.2
    assert set(scores[0]) == set(pa.POLICY_PROBES)
    with pytest.raises(UserError, match="condition"):
        pa.probe_scores({0: noise()}, bank, condition="environment")


def test_layer_features_read_the_prefix_at_each_layer(bank):
    from predroute.models.images import to_model_input
    from predroute.policies.normalize import quantile_stats
    from predroute.policies.runner import PolicyRunner
    from predroute.policies.tokenizer import WordTokenizer

    m = policy("special_full")
    tok = WordTokenizer.fit(list(bank.instructions), SMOKE.max_lang, SMOKE.vocab_size)
    runner = PolicyRunner(m, tok, {"actions": quantile_stats(np.eye(7)), "state": quantile_stats(bank.states)})
    feats = pa.layer_features(runner, bank, layers=[0, 1, 2], batch=16)
    assert set(feats) == {0, 1, 2} and feats[0].shape == (len(bank), 16, SMOKE.width)
    with torch.no_grad():
        first = m.vision_proj(m.vision(to_model_input(bank.images[:4], SMOKE.image_size)))
    torch.testing.assert_close(feats[0][:4], first)  # layer 0: after the projection, before the prefix
    assert not torch.allclose(feats[1], feats[2])
    scores = pa.layer_probes(runner, bank, layers=[0, 2], condition="position")
    assert set(scores) == {0, 2} and all(np.isfinite(v) for s in scores.values() for v in s.values())


# ----------------------------------------------------------------------------- special-token attention


def test_attention_shares_of_planted_weights():
    n, b, h, extra = 64, 3, 2, 12  # an 8 x 8 patch grid: 4 patches per region of the 4 x 4 grid
    region = pa_region(n)

    def weights(main: torch.Tensor, off_main: float = 0.0) -> torch.Tensor:
        """(N, N) rows over the main patches, scaled to 1 - off_main, the rest spread over extra keys."""
        rows = main / main.sum(-1, keepdim=True) * (1 - off_main)
        tail = torch.full((n, extra), off_main / extra)
        return torch.cat((rows, tail), -1).expand(b, h, n, n + extra)

    own = pa.attention_shares(weights(torch.eye(n)), n)
    assert torch.allclose(own["own_patch"], torch.ones(b)) and torch.allclose(own["same_region"], torch.ones(b))
    even = pa.attention_shares(weights(torch.ones(n, n), off_main=0.5), n)
    assert torch.allclose(even["same_region"], torch.full((b,), 1 / 16))
    assert torch.allclose(even["own_patch"], torch.full((b,), 1 / n))
    assert torch.allclose(even["on_main"], torch.full((b,), 0.5))
    in_region = pa.attention_shares(weights((region[:, None] == region[None, :]).float()), n)
    assert torch.allclose(in_region["same_region"], torch.ones(b))
    assert torch.allclose(in_region["own_patch"], torch.full((b,), 0.25))
    # patch k + 1 (row-major) shares k's 2 x 2 region when k's column is even: half the patches
    neighbour = pa.attention_shares(weights(torch.eye(n).roll(1, dims=1)), n)
    assert torch.allclose(neighbour["own_patch"], torch.zeros(b))
    assert torch.allclose(neighbour["same_region"], torch.full((b,), 0.5))
    with pytest.raises(ValueError, match="expected"):
        pa.attention_shares(torch.ones(b, h, 16, n), n)


def pa_region(n: int) -> torch.Tensor:
    from predroute.diagnostics.credit import region_index

    return region_index(n, 4)


def runner_for(model, bank):
    from predroute.policies.normalize import quantile_stats
    from predroute.policies.runner import PolicyRunner
    from predroute.policies.tokenizer import WordTokenizer

    tok = WordTokenizer.fit(list(bank.instructions), SMOKE.max_lang, SMOKE.vocab_size)
    return PolicyRunner(model, tok, {"actions": quantile_stats(np.eye(7)), "state": quantile_stats(bank.states)})


def test_run_special_records_the_attention_it_applies(bank):
    m = policy("anchored_full")
    runner = runner_for(m, bank)
    tokens = torch.from_numpy(runner.tokenizer.encode([str(s) for s in bank.instructions[:5]]))
    states = torch.from_numpy(runner.state_inputs({"state": bank.states[:5], "state_before": bank.states[:5]}))
    with torch.no_grad():
        main, _, _, kv, valid, pos = m._encode(bank.images[:5], tokens, states, bank.wrist[:5])
        special = m.interface.special(5)
        plain = m.run_special(special, kv, valid, pos[1])
        weights: list = []
        recorded = m.run_special(special, kv, valid, pos[1], attention=weights)
    torch.testing.assert_close(recorded, plain, atol=1e-5, rtol=1e-5)  # the explicit path is SDPA's
    assert len(weights) == SMOKE.depth
    m_special = SMOKE.num_patches
    for w in weights:
        assert w.shape == (5, SMOKE.heads, m_special, valid.shape[1] + m_special)
        torch.testing.assert_close(w.sum(-1), torch.ones(w.shape[:3]))
        assert (w[..., :valid.shape[1]][~valid[:, None, None, :].expand_as(w[..., :valid.shape[1]])] == 0).all()


def test_special_attention_of_a_query_free_block_is_spread_evenly(bank):
    m = policy("special_full")
    n = SMOKE.num_patches
    with torch.no_grad():  # block 1's queries are zero: it attends uniformly over every valid key
        m.blocks[0].attn.qkv.weight[:SMOKE.width].zero_()
        m.blocks[0].attn.qkv.bias[:SMOKE.width].zero_()
    runner = runner_for(m, bank)
    rows = np.arange(len(bank))
    shares = pa.special_attention(runner, bank, rows=rows, batch=7)
    assert len(shares["same_region"]) == SMOKE.depth
    tokens = runner.tokenizer.encode([str(s) for s in bank.instructions])
    n_keys = 2 * n + (tokens != 0).sum(1) + 1 + n  # both cameras, the prompt, the state, the special tokens
    assert shares["on_main"][0] == pytest.approx(float(np.mean(n / n_keys)), rel=1e-5)
    assert shares["same_region"][0] == pytest.approx(1 / 16, rel=1e-5)  # N = 16: one patch per region
    assert shares["own_patch"][0] == pytest.approx(1 / n, rel=1e-5)
    unperturbed = np.nonzero(bank.condition == "none")[0]
    assert pa.special_attention(runner, bank) == pa.special_attention(runner, bank, rows=unperturbed)
    with pytest.raises(UserError, match="M = N"):
        pa.special_attention(runner_for(policy("vision"), bank), bank)  # no special tokens


# ----------------------------------------------------------------------------- the association


def test_association_matches_numpy_and_draws_the_scatter(tmp_path):
    r2 = [0.30, 0.36, 0.41, 0.45, 0.50, 0.52]
    success = [40.0, 47.0, 45.0, 55.0, 58.0, 63.0]
    points = [(f"ckpt{i}", a, b) for i, (a, b) in enumerate(zip(r2, success, strict=True))]
    out = pa.association(points, tmp_path / "assoc.png", layer=2)
    assert out["r"] == pytest.approx(np.corrcoef(r2, success)[0, 1])
    assert out["low"] < out["r"] < out["high"] and out["n"] == 6 and out["layer"] == 2
    assert (tmp_path / "assoc.png").stat().st_size > 0
    with pytest.raises(UserError, match="at least 4"):
        pa.association(points[:3])
