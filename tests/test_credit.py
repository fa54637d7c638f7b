"""Credit diagnostics (Appendix C.1) on tiny models that implement the `terms` protocol."""

import math

import numpy as np
import pytest
import torch
from torch import nn

from predroute.diagnostics import credit
from predroute.routing import draw_permutation, route


class Mixer(nn.Module):
    """Tiny terms-protocol model: embed -> (local | one attention layer | uniform mean) -> route -> head.

    obs_t, obs_th: (B, N, C) float "patches"; the per-target loss is the squared error of a linear
    forecast of a fixed random projection of obs_th.
    """

    def __init__(self, kind: str, n: int = 64, c: int = 6, d: int = 8, mode: str = "native", seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.kind, self.mode, self.n = kind, mode, n
        self.embed = nn.Linear(c, d)
        self.attn = nn.MultiheadAttention(d, 2, batch_first=True)
        self.head = nn.Linear(d, 4)
        self.teacher = nn.Linear(c, 4).requires_grad_(False)
        self.perm_gen = torch.Generator().manual_seed(seed + 100)

    def terms(self, obs_t, obs_th):
        acts = self.embed(obs_t)  # (B, N, D) in the graph
        if self.kind == "local":
            z = acts
        elif self.kind == "attn":
            z = acts + self.attn(acts, acts, acts, need_weights=False)[0]
        else:  # "mean": every target reads the same average of all patches
            z = acts.mean(dim=1, keepdim=True).expand_as(acts)
        perm = draw_permutation(z.shape[0], z.shape[1], self.perm_gen) if self.mode == "shuffle" else None
        z = route(z, self.mode, perm)
        loss = (self.head(z) - self.teacher(obs_th)).pow(2).mean(dim=-1)  # (B, N)
        return acts, loss


def _obs(b, n=64, c=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, n, c, generator=g), torch.randn(b, n, c, generator=g)


def test_region_index_on_the_8x8_patch_grid():
    idx = credit.region_index(64, 4)
    assert idx[[0, 1, 8, 9]].tolist() == [0, 0, 0, 0]
    assert idx[[6, 7, 14, 15]].tolist() == [3, 3, 3, 3]
    assert idx[63].item() == 15
    assert torch.bincount(idx).tolist() == [4] * 16
    with pytest.raises(ValueError, match="square grid"):
        credit.region_index(60, 4)


def test_batched_regional_gradients_equal_the_16_pass_loop():
    model = Mixer("attn")
    obs_t, obs_th = _obs(3)
    batched = credit.regional_gradients(model.terms, obs_t, obs_th)
    loop = credit.regional_gradients_loop(model.terms, obs_t, obs_th)
    assert batched.shape == (16, 3, 64, 8)
    assert torch.allclose(batched, loop, rtol=1e-5, atol=1e-7)
    chunked = credit.regional_gradients(model.terms, obs_t, obs_th, chunk=5)
    assert torch.allclose(chunked, batched, rtol=1e-6, atol=1e-8)
    share = credit.same_region_share(model.terms, obs_t, obs_th)
    assert share == pytest.approx(credit.same_region_share_loop(model.terms, obs_t, obs_th), abs=1e-6)
    # the attention mixer keeps the residual identity route: above chance, below a purely local model
    assert 1 / 16 < share < 1.0


def test_local_model_has_share_one_and_uniform_model_has_chance():
    obs_t, obs_th = _obs(4)
    assert credit.same_region_share(Mixer("local").terms, obs_t, obs_th) == pytest.approx(1.0, abs=1e-9)
    assert credit.same_region_share(Mixer("mean").terms, obs_t, obs_th) == pytest.approx(1 / 16, abs=1e-6)


def test_shuffled_route_is_at_chance_in_expectation():
    obs_t, obs_th = _obs(256, seed=1)
    model = Mixer("local", mode="shuffle")
    audit = credit.audit_batch(model.terms, obs_t, obs_th)
    assert audit.same_region_share.mean().item() == pytest.approx(1 / 16, abs=0.01)
    # and the diagnostic's own shuffled-route reference on an unshuffled local model
    local = credit.audit_batch(Mixer("local").terms, obs_t, obs_th, generator=torch.Generator().manual_seed(2))
    assert local.same_region_share.mean().item() == pytest.approx(1.0, abs=1e-9)
    assert local.shuffled_share.mean().item() == pytest.approx(1 / 16, abs=0.01)
    # a permutation of the patches does not change the centered gradient rank
    assert torch.allclose(audit.centered_grad_rank.mean(), local.centered_grad_rank.mean(), rtol=0.05)


def test_routing_and_region_matrices_are_consistent():
    model = Mixer("attn", seed=3)
    obs_t, obs_th = _obs(2, seed=3)
    audit = credit.audit_batch(model.terms, obs_t, obs_th)
    assert audit.routing.shape == (16, 64) and audit.regions.shape == (16, 16)
    assert torch.allclose(audit.routing.sum(dim=1), torch.ones(16, dtype=torch.float64))
    assert torch.allclose(audit.regions.sum(dim=1), torch.ones(16, dtype=torch.float64))
    assert audit.regions.diagonal().mean().item() == pytest.approx(audit.same_region_share.mean().item())
    m = credit.credit_map(audit.routing, source=5)
    assert m.shape == (8, 8)
    assert torch.equal(m.flatten(), audit.routing[5])


def test_centered_grad_rank_of_known_spectra():
    n, d, k = 64, 16, 5
    g = torch.Generator().manual_seed(0)
    basis = torch.randn(n, k, generator=g, dtype=torch.float64)
    basis -= basis.mean(dim=0)  # orthogonal to the all-ones vector: centering keeps it
    q, _ = torch.linalg.qr(basis)
    v, _ = torch.linalg.qr(torch.randn(d, k, generator=g, dtype=torch.float64))
    G = q @ v.T + torch.randn(1, d, generator=g, dtype=torch.float64)  # shared component is removed
    ranks = credit.centered_grad_rank_from_gradient(torch.stack([G, 3.0 * G]))
    assert torch.allclose(ranks, torch.full((2,), float(k), dtype=torch.float64))
    # unequal spectrum: exp(entropy) of p = s^2 / sum s^2
    s = torch.tensor([3.0, 1.0, 1.0], dtype=torch.float64)
    G2 = q[:, :3] @ torch.diag(s) @ v[:, :3].T
    p = s**2 / (s**2).sum()
    expected = math.exp(-(p * p.log()).sum().item())
    assert credit.centered_grad_rank_from_gradient(G2[None]).item() == pytest.approx(expected)


def test_centered_grad_rank_from_terms_matches_the_audit():
    model = Mixer("attn", seed=4)
    obs_t, obs_th = _obs(3, seed=4)
    audit = credit.audit_batch(model.terms, obs_t, obs_th)
    rank = credit.centered_grad_rank(model.terms, obs_t, obs_th)
    assert rank == pytest.approx(audit.centered_grad_rank.mean().item(), rel=1e-4)
    assert 1.0 < rank <= 8.0  # at most min(N - 1, D)


def test_pooled_targets_over_a_finer_patch_grid():
    """A region-pooled forecast (Nt = 16 targets) over 256 patches, as in the pi0.5 analysis."""

    def terms(obs_t, obs_th):
        acts = obs_t.clone().requires_grad_(True)  # (B, 256, C)
        idx = credit.region_index(256, 4)
        z = torch.stack([acts[:, idx == r].mean(dim=1) for r in range(16)], dim=1)  # (B, 16, C)
        return acts, (z - obs_th[:, :16]).pow(2).sum(dim=-1)

    obs_t, obs_th = _obs(2, n=256)
    assert credit.same_region_share(terms, obs_t, obs_th) == pytest.approx(1.0, abs=1e-9)


def test_blocked_route_gives_undefined_share():
    obs_t, obs_th = _obs(2)
    share = credit.same_region_share(Mixer("attn", mode="block").terms, obs_t, obs_th)
    assert math.isnan(share)


def test_credit_figures_are_written(tmp_path):
    obs_t, obs_th = _obs(2)
    maps, mats, shares = {}, {}, {}
    for kind in ("local", "attn", "mean"):
        audit = credit.audit_batch(Mixer(kind).terms, obs_t, obs_th)
        maps[kind] = credit.credit_map(audit.routing, source=5)
        mats[kind] = audit.regions
        shares[kind] = audit.same_region_share.mean().item()
    credit.plot_credit_maps(maps, 5, 4, tmp_path / "maps.png", shares)
    credit.plot_region_matrices(mats, tmp_path / "regions.png", shares)
    for name in ("maps.png", "regions.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["maps.png", "regions.png"]


# ---------------------------------------------------------------- the real ForecastModel

def _forecast_model(**kw):
    import dataclasses

    from predroute.models.forecast import ForecastModelConfig, build_model

    # 8x8 patch grid (as the paper's) at a tiny size: 32x32 input, 4x4 patches, 2 blocks of width 32
    cfg = ForecastModelConfig(image_size=32, patch_size=4, depth=2, width=32, heads=2, horizon=4)
    return build_model(dataclasses.replace(cfg, **kw), seed=0).eval()


def _frames(b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, 3, 32, 32, generator=g)
    return x, (x + 0.2 * torch.rand(b, 3, 32, 32, generator=g)).clamp(0, 1)


@pytest.mark.parametrize("kw", [dict(interface="vision"), dict(interface="special"),
                                dict(interface="vision", readout_route="shuffle")])
def test_forecast_model_batched_share_equals_16_pass_loop(kw):
    model = _forecast_model(**kw)
    obs_t, obs_th = _frames()
    batched = credit.regional_gradients(model.credit_terms, obs_t, obs_th)
    loop = credit.regional_gradients_loop(model.credit_terms, obs_t, obs_th)
    assert torch.allclose(batched, loop, rtol=1e-4, atol=1e-9)
    share = credit.same_region_share(model.credit_terms, obs_t, obs_th)
    assert share == pytest.approx(credit.same_region_share_loop(model.credit_terms, obs_t, obs_th), abs=1e-5)
    if kw == dict(interface="vision"):
        assert share > 0.3  # the residual identity route keeps credit local at initialization


@pytest.mark.parametrize("untied", [True, False])
def test_blocked_attention_route_gives_zero_forecast_gradient_to_the_visual_stream(untied):
    model = _forecast_model(interface="special", positions="rope", special_index="anchored",
                            untied=untied, attn_route="block")
    obs_t, obs_th = _frames()
    grads = credit.regional_gradients(model.credit_terms, obs_t, obs_th)
    assert torch.count_nonzero(grads) == 0
    loss, _ = model(obs_t, obs_th)
    loss.backward()
    visual = [p.grad for n, p in model.encoder.visual.named_parameters() if n.startswith("blocks")]
    nonzero = sum(int(torch.count_nonzero(g)) for g in visual if g is not None)
    if untied:  # returned attention credit is the visual stream's only signal: blocking leaves none
        assert nonzero == 0
    else:  # shared weights still learn from the special-token stream
        assert nonzero > 0


# ---------------------------------------------------------------- the command line

def test_audit_credit_init_prints_one_json_object(capsys, tmp_path):
    import json

    from predroute.cli import main

    out = {}
    for interface in ("vision", "special"):
        rc = main(["audit", "credit", "--init", "--preset", "smoke", "--interface", interface, "--seeds", "0", "1",
                   "--clips", "4", "--episodes", "1", "--json", "--out", str(tmp_path / interface)])
        assert rc == 0
        out[interface] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for res in out.values():
        assert res["same_region_share"]["per_seed"] and len(res["same_region_share"]["per_seed"]) == 2
        assert set(res["centered_grad_rank"]) == {"mean", "std", "per_seed"}
        for cell in (res["same_region_share"], res["centered_grad_rank"]):  # sample std over seeds
            assert cell["std"] == pytest.approx(float(np.std(cell["per_seed"], ddof=1)))
    assert out["vision"]["same_region_share"]["mean"] > 0.2
    assert out["special"]["same_region_share"]["mean"] == pytest.approx(1 / 16, abs=0.01)
    assert sorted(p.name for p in (tmp_path / "vision").iterdir()) == ["credit.json", "credit_map.png",
                                                                       "region_routing.png"]


def test_audit_credit_one_seed_has_no_std(capsys):
    """One initialization has no spread: std is null in the JSON (as in the study tables), not 0."""
    import json

    from predroute.cli import main

    assert main(["audit", "credit", "--init", "--preset", "smoke", "--seeds", "3", "--clips", "2",
                 "--episodes", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("same_region_share", "centered_grad_rank"):
        assert res[key]["std"] is None and res[key]["mean"] == res[key]["per_seed"][0]


def test_audit_credit_needs_exactly_one_of_run_and_init(capsys, tmp_path):
    from predroute.cli import main

    assert main(["audit", "credit"]) == 2
    assert "either a RUN" in capsys.readouterr().err
    assert main(["audit", "credit", str(tmp_path), "--init"]) == 2
