"""The VLA policy (issue 13): rotary indices, isolation, targets, flow matching, the one loop, the runner."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from predroute.errors import UserError
from predroute.policies.model import PolicyConfig, build_policy
from predroute.policies.normalize import Normalizer, quantile_stats
from predroute.policies.runner import PolicyRunner, episode_noise, load_policy
from predroute.policies.tokenizer import UNK, WordTokenizer
from predroute.train import checkpoint as ckpt
from predroute.train.loop import train
from predroute.train.presets import POLICY_PRESETS, PolicyTrainConfig, load_config

SMOKE = POLICY_PRESETS["smoke"].model


def model(interface: str = "none", seed: int = 0, **kw):
    return build_policy(dataclasses.replace(SMOKE, interface=interface, **kw), seed=seed)


def batch(cfg: PolicyConfig, b: int = 3, n_words=(5, 9, 12), seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    s = cfg.image_size
    tokens = np.zeros((b, cfg.max_lang), np.int64)
    for i in range(b):
        tokens[i, :n_words[i % len(n_words)]] = rng.integers(2, 30, n_words[i % len(n_words)])
    out = {"images": torch.from_numpy(rng.integers(0, 256, (b, s, s, 3), dtype=np.uint8)),
           "wrist": torch.from_numpy(rng.integers(0, 256, (b, s, s, 3), dtype=np.uint8)),
           "future": torch.from_numpy(rng.integers(0, 256, (b, s, s, 3), dtype=np.uint8)),
           "tokens": torch.from_numpy(tokens),
           "state": torch.from_numpy(rng.uniform(-1, 1, (b, cfg.state_dim)).astype(np.float32)),
           "actions": torch.from_numpy(rng.uniform(-1, 1, (b, cfg.action_horizon, cfg.action_dim)).astype(np.float32))}
    return out


def offsets(m, n_words: int) -> torch.Tensor:
    """Special token k's RoPE index minus main patch k's (patch k sits at index k)."""
    cfg = m.cfg
    tokens = torch.zeros(1, cfg.max_lang, dtype=torch.long)
    tokens[0, :n_words] = 5
    x = batch(cfg, 1)
    main = torch.zeros(1, 3, cfg.image_size, cfg.image_size)
    _, valid, _, n_visual = m.embed_prefix(main, tokens, x["state"], main)
    prefix, special, suffix = m.positions(valid, n_visual)
    assert torch.equal(prefix[0, :cfg.num_patches], torch.arange(cfg.num_patches))
    return special[0] - torch.arange(special.shape[1]), prefix, suffix


def test_anchored_offsets_do_not_move_with_the_prompt_and_native_ones_do():
    n, d = SMOKE.num_patches, 2 * SMOKE.num_patches  # main + wrist visual positions
    anchored, native = model("anchored_full"), model("special_full")
    for words in (3, 7, 12):
        off, _, suffix = offsets(anchored, words)
        assert torch.equal(off, torch.full((n,), d))  # D for every k and every prompt
        assert suffix[0, 0] == d + n  # the action suffix follows the (shifted) prefix
        off, prefix, suffix = offsets(native, words)
        assert torch.equal(off, torch.full((n,), d + words + 1))  # after the words and the state token
        assert suffix[0, 0] == d + words + 1 + n


def test_padding_does_not_advance_the_rotary_index():
    m = model("none")
    short, suffix_short = offsets_none(m, 4)
    long, suffix_long = offsets_none(m, 9)
    assert suffix_long[0, 0] - suffix_short[0, 0] == 5  # five more valid words, five more positions
    # the state token (last prefix slot) sits right after the last valid word, whatever the padding
    assert short[0, -1] == 2 * SMOKE.num_patches + 4 and long[0, -1] == 2 * SMOKE.num_patches + 9


def offsets_none(m, n_words):
    cfg = m.cfg
    tokens = torch.zeros(1, cfg.max_lang, dtype=torch.long)
    tokens[0, :n_words] = 5
    main = torch.zeros(1, 3, cfg.image_size, cfg.image_size)
    _, valid, _, n_visual = m.embed_prefix(main, tokens, torch.zeros(1, cfg.state_dim), main)
    prefix, special, suffix = m.positions(valid, n_visual)
    assert special is None
    return prefix, suffix


def test_special_tokens_are_isolated_at_training_and_inference():
    m = model("special_full")
    x = batch(m.cfg)
    noise = torch.randn(3, m.cfg.action_horizon, m.cfg.action_dim, generator=torch.Generator().manual_seed(0))
    act = m.sample_actions(x["images"], x["tokens"], x["state"], noise, x["wrist"])
    torch.manual_seed(1)
    _, parts = m(**x)
    with torch.no_grad():
        m.interface.special.tokens.add_(torch.randn_like(m.interface.special.tokens))
    assert torch.equal(act, m.sample_actions(x["images"], x["tokens"], x["state"], noise, x["wrist"]))
    torch.manual_seed(1)
    _, perturbed = m(**x)
    assert torch.equal(parts["action_loss"], perturbed["action_loss"])  # bit-identical flow-matching loss
    assert not torch.equal(parts["forecast_loss"], perturbed["forecast_loss"])  # the specials do forecast
    # and no gradient of the action loss reaches them
    m.zero_grad()
    torch.manual_seed(1)
    main, _, out, kv, valid, pos = m._encode(x["images"], x["tokens"], x["state"], x["wrist"])
    m.flow_loss(x["actions"], kv, valid, pos[2]).backward()
    assert m.interface.special.tokens.grad is None


def test_the_prefix_never_reads_the_suffix():
    m = model("vision")
    x = batch(m.cfg)
    a = m.sample_actions(x["images"], x["tokens"], x["state"], torch.zeros(3, 4, 7), x["wrist"])
    b = m.sample_actions(x["images"], x["tokens"], x["state"], torch.ones(3, 4, 7), x["wrist"])
    assert not torch.equal(a, b)
    # one sample's actions do not depend on the others in the batch (no cross-sample attention)
    solo = m.sample_actions(x["images"][:1], x["tokens"][:1], x["state"][:1], torch.zeros(1, 4, 7), x["wrist"][:1])
    torch.testing.assert_close(solo, a[:1], rtol=1e-5, atol=1e-5)


def reference_actions(m, x, noise):
    """`sample_actions` written plainly: the whole prefix over the padded tokens, per-sample flow times,
    and in every layer of every Euler step the prefix keys/values concatenated with the suffix's."""
    with torch.no_grad():
        _, _, _, kv, valid, pos = m._encode(x["images"], x["tokens"], x["state"], x["wrist"])
        b, steps = noise.shape[0], m.cfg.num_steps
        rope, keys = m._rope(pos[2]), torch.cat((valid, valid.new_ones(b, noise.shape[1])), 1)[:, None, None]
        a, dt = noise, -1.0 / steps
        for i in range(steps):
            h, cond = m.embed_suffix(a, torch.full((b,), 1.0 + i * dt))
            for blk, (kp, vp) in zip(m.expert, kv, strict=True):
                q, k, v = blk.attn_in(h, rope, cond)
                o = torch.nn.functional.scaled_dot_product_attention(q, torch.cat((kp, k), 2), torch.cat((vp, v), 2),
                                                                     attn_mask=keys)
                h = blk.attn_out(h, o, cond)
            h = m.expert_norm(h)
            if m.final_modulation is not None:
                shift, scale = m.final_modulation(cond).chunk(2, dim=-1)
                h = h * (1 + scale[:, None]) + shift[:, None]
            a = a + dt * m.action_out(h)
    return a


@pytest.mark.parametrize("conditioning", ["adanorm", "concat"])
def test_fast_sampling_equals_the_plain_computation(conditioning):
    """sample_actions' shortcuts (trimmed padding, keys/values only from the last prefix block, the
    reused key/value buffers, one time condition per step) change no action beyond float rounding."""
    m = model("vision", time_conditioning=conditioning)
    torch.manual_seed(0)
    for p in m.parameters():  # zero-initialized modulations would hide a wrong time condition
        p.data.add_(0.05 * torch.randn_like(p))
    x = batch(m.cfg, b=4, n_words=(3, 7))  # every row padded: trim_padding drops columns
    noise = torch.randn(4, m.cfg.action_horizon, m.cfg.action_dim, generator=torch.Generator().manual_seed(1))
    fast, plain = m.sample_actions(x["images"], x["tokens"], x["state"], noise, x["wrist"]), reference_actions(m, x, noise)
    torch.testing.assert_close(fast, plain, rtol=1e-5, atol=1e-5)
    assert (fast - noise).abs().max() > 0.1  # the flow moved the noise: the comparison is not vacuous
    late = reference_actions(m, x, noise.flip(0))  # a wrong pairing of noise and sample would show
    assert (late - fast).abs().max() > 1e-2


def test_shuffled_future_only_reassigns_the_residuals():
    torch.manual_seed(0)
    m = model("vision_shuffled")
    x = batch(m.cfg, b=6, n_words=(4,))
    main = m._inputs(x["images"], x["wrist"])[0]
    import predroute.policies.model as pm
    seen = {}
    real_loss = pm.forecast_loss

    def loss_spy(r_hat, r, eps):
        seen["r"] = r
        return real_loss(r_hat, r, eps)
    pm.forecast_loss = loss_spy
    try:
        torch.manual_seed(3)
        m(**x)
    finally:
        pm.forecast_loss = real_loss
    with torch.no_grad():
        from predroute.models.images import to_model_input
        plain = m.target(to_model_input(x["future"], m.cfg.image_size)) - m.target(main)
    shuffled = seen["r"]
    assert not torch.equal(shuffled, plain)
    # same multiset of per-sample targets, each sample scored against one other sample's residual
    match = [[torch.equal(shuffled[i], plain[j]) for j in range(6)] for i in range(6)]
    assert all(sum(row) == 1 for row in match) and all(sum(col) == 1 for col in zip(*match, strict=True))


def test_none_has_no_forecast_parameters_and_region_targets_are_pooled():
    none, vision, special = model("none"), model("vision"), model("special16")
    names = {n for n, _ in none.named_parameters()}
    assert not any(n.startswith(("interface", "target")) for n in names)
    assert names < {n for n, _ in vision.named_parameters()}
    assert special.interface.n_targets == 16 and special.interface.special.tokens.shape[1] == 16
    loss, parts = special(**batch(special.cfg))
    assert parts["per_target"].shape == (3, 16)
    assert "forecast_loss" not in none(**batch(none.cfg))[1]


def test_ema_target_receives_no_gradient_and_moves_by_the_momentum():
    m = model("vision")
    loss, _ = m(**batch(m.cfg))
    loss.backward()
    assert all(p.grad is None and not p.requires_grad for p in m.target.parameters())
    assert any(p.grad is not None for p in m.vision.parameters())
    before = [p.clone() for p in m.target.parameters()]
    with torch.no_grad():
        for p in m.vision.parameters():
            p.add_(1.0)
    m.update_target()
    for b, t, o in zip(before, m.target.parameters(), m.vision.parameters(), strict=True):
        torch.testing.assert_close(t, 0.996 * b + 0.004 * o)


def fit(m, x: dict, steps: int) -> None:
    """Adam (lr 2e-3) on one batch for `steps` steps, seeded."""
    opt = torch.optim.Adam(m.parameters(), lr=2e-3)
    torch.manual_seed(0)
    for _ in range(steps):
        loss, _ = m(**x)
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_flow_matching_overfits_one_tiny_batch():
    m = model("none", time_conditioning="adanorm")
    x = batch(m.cfg, b=2)
    noise = torch.randn(2, 4, 7, generator=torch.Generator().manual_seed(0))
    before = (m.sample_actions(x["images"], x["tokens"], x["state"], noise, x["wrist"]) - x["actions"]).pow(2).mean()
    fit(m, x, 300)
    after = (m.sample_actions(x["images"], x["tokens"], x["state"], noise, x["wrist"]) - x["actions"]).pow(2).mean()
    assert after < 0.05 < before, (float(before), float(after))


def test_both_time_conditionings_train():
    for mode in ("adanorm", "concat"):
        m = model("none", time_conditioning=mode)
        loss, _ = m(**batch(m.cfg))
        loss.backward()
        assert torch.isfinite(loss)


def test_tokenizer_maps_unseen_words_to_unk_and_round_trips(tmp_path):
    tok = WordTokenizer.fit(["pick up the ketchup and place it in the basket"], max_len=8, capacity=64)
    ids = tok.encode(["grab the ketchup, please!", "pick up the ketchup and place it in the basket"])
    assert ids[0, :4].tolist() == [UNK, tok.index["the"], tok.index["ketchup"], UNK] and ids[0, 4] == 0
    assert (ids[1] != 0).sum() == 8  # cut at max_len
    tok.save(tmp_path)
    assert np.array_equal(WordTokenizer.load(tmp_path).encode(["grab the ketchup"]), tok.encode(["grab the ketchup"]))
    small = WordTokenizer.fit(["a b c d e"], max_len=8, capacity=4)
    assert small.encode(["a b c"])[0, :3].tolist() == [2, 3, UNK]
    with pytest.raises(UserError, match="tokenizer.json"):
        WordTokenizer.load(tmp_path / "nowhere")


def test_normalizer_round_trips_and_keeps_constant_dims():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0, 0.3, (500, 3)), np.zeros((500, 3)), np.sign(rng.normal(size=(500, 1)))], 1)
    stats = quantile_stats(x)
    norm = Normalizer(stats["q01"], stats["q99"])
    y = norm(x)
    assert np.abs(np.quantile(y[:, :3], [0.01, 0.99], axis=0) - [[-1], [1]]).max() < 1e-3
    np.testing.assert_allclose(norm.inverse(y), x, atol=1e-5)
    assert np.all(norm.inverse(y)[:, 3:6] == 0.0)


def test_noise_is_seeded_per_episode_and_step():
    a = episode_noise(np.array([3, 4]), np.array([0, 8]), (4, 7))
    b = episode_noise(np.array([4]), np.array([8]), (4, 7))
    assert torch.equal(a[1], b[0]) and not torch.equal(a[0], a[1])


@pytest.fixture
def cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("PREDROUTE_CACHE", str(tmp_path_factory.getbasetemp() / "policy_cache"))


def smoke_cfg(**kw) -> PolicyTrainConfig:
    cfg = POLICY_PRESETS["smoke"]
    model_kw = {k: kw.pop(k) for k in list(kw) if k in {f.name for f in dataclasses.fields(PolicyConfig)}}
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **model_kw), **kw)


@pytest.mark.parametrize("augment_shift", [0, 2])
def test_killed_and_resumed_policy_run_equals_an_uninterrupted_one(tmp_path, cache, monkeypatch, augment_shift):
    cfg = smoke_cfg(interface="vision", steps=4, checkpoint_every=2, augment_shift=augment_shift)
    ref = train(cfg, tmp_path / "ref")
    run = tmp_path / "run"
    real = ckpt.save_checkpoint

    def save_then_die(*a, **k):
        real(*a, **k)
        raise KeyboardInterrupt  # killed right after the step-2 checkpoint
    monkeypatch.setattr(ckpt, "save_checkpoint", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, run)
    monkeypatch.setattr(ckpt, "save_checkpoint", real)
    assert not (run / "final").exists() and ckpt.list_checkpoints(run)
    train(cfg, run)
    a, b = load_file(str(ref / "final" / "model.safetensors")), load_file(str(run / "final" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert isinstance(load_config(run / "config.json"), PolicyTrainConfig)
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2, 3, 4] and "forecast_loss" in lines[0]


def test_runner_acts_in_env_units_and_batching_does_not_change_an_episode(tmp_path, cache):
    run = train(smoke_cfg(interface="special16", steps=2), tmp_path / "run")
    policy = load_policy(run, replan=2)
    assert isinstance(policy, PolicyRunner) and policy.wrist and policy.image_size == 32
    x = batch(policy.model.cfg)
    obs = {"agentview": x["images"].numpy(), "wrist": x["wrist"].numpy(), "state": np.zeros((3, 7), np.float32),
           "instruction": ["pick up the ketchup", "put the bowl on the plate now", "zzz unseen words"],
           "seed": np.array([0, 1, 2]), "t": np.array([0, 5, 9])}
    chunk = policy.act(obs)
    assert chunk.shape == (3, 4, 7) and chunk.dtype == np.float32 and np.abs(chunk).max() <= 1.0
    one = policy.act({k: v[1:2] for k, v in obs.items()})
    np.testing.assert_allclose(one[0], chunk[1], atol=1e-5)
    with pytest.raises(UserError, match="replan"):
        load_policy(run, replan=99)
    with pytest.raises(UserError, match="config"):
        load_policy(tmp_path / "nowhere")


def test_bf16_and_noise_scale_inference_options(tmp_path, cache):
    run = train(smoke_cfg(interface="none", steps=2), tmp_path / "run")
    fp32, bf16 = load_policy(run), load_policy(run, precision="bf16")
    x = batch(fp32.model.cfg)
    obs = {"agentview": x["images"].numpy(), "wrist": x["wrist"].numpy(), "state": np.zeros((3, 7), np.float32),
           "instruction": ["pick up the ketchup", "put the bowl on the plate now", "open the drawer"],
           "seed": np.array([0, 1, 2]), "t": np.array([0, 5, 9])}
    a, b = fp32.act(obs), bf16.act(obs)
    assert b.dtype == np.float32 and b.shape == a.shape
    assert not np.array_equal(a, b)  # autocast really ran: bf16 products round differently
    np.testing.assert_allclose(b, a, atol=0.05)  # ... but it is the same policy
    assert all(p.dtype == torch.float32 for p in bf16.model.parameters())
    np.testing.assert_array_equal(fp32.act(obs), a)  # and the fp32 runner is untouched by it
    int8 = load_policy(run, precision="int8")  # an int8 copy (policies.quantize); the run's weights unchanged
    c = int8.act(obs)
    assert not np.array_equal(a, c) and c.dtype == np.float32
    np.testing.assert_allclose(c, a, atol=0.05)
    np.testing.assert_array_equal(int8.act({k: v[1:2] for k, v in obs.items()})[0], c[1])  # batch-invariant
    with pytest.raises(UserError, match="precision"):
        load_policy(run, precision="fp16")
    # noise_scale 0: the deterministic flow, the same chunk whatever the episode's noise seed
    zero = load_policy(run, noise_scale=0.0)
    same = {k: np.asarray(v)[[0, 0]] for k, v in obs.items()}
    same["seed"] = np.array([3, 4])
    det = zero.act(same)
    # the same chunk up to the kernels' per-row rounding (bitwise on Intel's MKL path, ~3e-8 on AMD's AVX2
    # one); the episode noise, were it still drawn, would move it by ~0.1
    np.testing.assert_allclose(det[0], det[1], rtol=0, atol=1e-6)
    assert not np.array_equal(*fp32.act(same))  # with noise the two seeds differ
    with pytest.raises(UserError, match="noise_scale"):
        load_policy(run, noise_scale=-1.0)


def test_learning_curve_has_one_paired_point_per_kept_checkpoint(tmp_path, cache):
    from predroute.eval.curve import learning_curve

    run = train(smoke_cfg(interface="none", steps=4, checkpoint_every=2, keep_checkpoints=5), tmp_path / "run")
    curve = learning_curve(run, trials=1, suites=("object",), out=tmp_path / "curve")
    assert [p["step"] for p in curve["points"]] == [2, 4]  # the step-2 checkpoint and the final weights
    assert all(0.0 <= p["mean"] <= 100.0 and p["minutes"] is not None for p in curve["points"])  # percent
    for name in ("curve.json", "curve.md", "curve.png"):
        assert (tmp_path / "curve" / name).is_file()
    seeds = [[json.loads(line)["seed"] for line in sorted((tmp_path / "curve" / d / "records").glob("*.jsonl"))[0]
              .read_text().splitlines()] for d in ("step_0000002", "step_0000004")]
    assert sorted(seeds[0]) == sorted(seeds[1])  # the same episodes at every checkpoint


def test_random_shift_moves_the_content_by_the_offset_and_repeats_the_edges():
    from predroute.policies.data import random_shift

    frames = np.zeros((3, 8, 8, 3), np.uint8)
    frames[:, 3, 4] = 200  # one bright pixel at (3, 4)
    frames[:, :, 0] = 50  # a left edge column
    out = random_shift(frames, np.array([[0, 0], [2, -1], [-3, 3]]), pad=3)
    assert np.array_equal(out[0], frames[0])
    assert np.argwhere(out[1, ..., 0] == 200).tolist() == [[5, 3]]
    assert np.argwhere(out[2, ..., 0] == 200).tolist() == [[0, 7]]
    assert (out[2, :, :4, 0] == 50).all()  # shifted right by 3: the edge column is repeated
    assert out.dtype == np.uint8 and out.shape == frames.shape


def test_augmented_batches_share_the_main_offset_vary_by_epoch_and_resume_exactly():
    from predroute.data.schema import Episode
    from predroute.policies.data import PolicySampler, random_shift
    from predroute.policies.normalize import compute_norm_stats

    rng = np.random.default_rng(0)
    cfg = dataclasses.replace(SMOKE, interface="vision")
    eps = [Episode(agentview=rng.integers(0, 255, (12, 32, 32, 3), dtype=np.uint8),
                   wrist=rng.integers(0, 255, (12, 32, 32, 3), dtype=np.uint8),
                   actions=rng.normal(size=(12, 7)).astype(np.float32), instruction=f"pick the thing {i}",
                   task_id=i, state=rng.normal(size=(12, 7)).astype(np.float32)) for i in range(3)]
    tok, stats = WordTokenizer.fit([e.instruction for e in eps], cfg.max_lang, cfg.vocab_size), compute_norm_stats(eps)
    plain = PolicySampler(eps, cfg, tok, stats, seed=1)
    aug = PolicySampler(eps, cfg, tok, stats, seed=1, augment_shift=3)
    clips = aug.sample_clips(8)
    got, ref = aug.batch(clips), plain.batch(clips)
    off = aug.shift_offsets(clips)
    assert np.abs(off).max() <= 3 and np.abs(off).sum() > 0
    assert np.array_equal(got["images"], random_shift(ref["images"], off[:, 0], 3))
    assert np.array_equal(got["future"], random_shift(ref["future"], off[:, 0], 3))  # the same offset as now
    assert np.array_equal(got["wrist"], random_shift(ref["wrist"], off[:, 1], 3))
    assert np.array_equal(got["actions"], ref["actions"]) and np.array_equal(got["state"], ref["state"])
    state = aug.state_dict()
    nxt = aug.batch(aug.sample_clips(8))
    again = PolicySampler(eps, cfg, tok, stats, seed=1, augment_shift=3)
    again.load_state_dict(state)
    assert all(np.array_equal(nxt[k], v) for k, v in again.batch(again.sample_clips(8)).items())
    aug.epoch += 1  # the same rows in another epoch draw other offsets
    assert not np.array_equal(aug.shift_offsets(clips), off)


def test_augment_shift_flag_is_checked():
    with pytest.raises(UserError, match="augment_shift"):
        smoke_cfg(augment_shift=-1)


def test_dart_demonstrations_have_their_own_cache_and_refuse_given_data(tmp_path, cache):
    from predroute.policies.data import policy_data_paths
    from predroute.train.data import tabletop_cache_path

    assert tabletop_cache_path("object", 10, 32, 0, True) != tabletop_cache_path("object", 10, 32, 0, True, 0.1)
    assert tabletop_cache_path("object", 10, 32, 0, True, 0.0) == tabletop_cache_path("object", 10, 32, 0, True)
    (tmp_path / "demos.hdf5").write_bytes(b"")
    with pytest.raises(UserError, match="--demo-noise"):
        policy_data_paths(smoke_cfg(demo_noise=0.1, data=str(tmp_path / "demos.hdf5")))
    with pytest.raises(UserError, match="demo_noise"):
        smoke_cfg(demo_noise=-1.0)


def test_init_vision_copies_a_forecasting_runs_visual_stream_into_tower_and_target(tmp_path, cache):
    from safetensors.torch import save_file

    from predroute.models.config import ForecastModelConfig, visual_stream
    from predroute.policies.model import init_vision_tower

    def fake_run(name: str, **model_kw):  # a forecasting run dir: config.json + final weights
        mcfg = ForecastModelConfig(**model_kw)
        vit = visual_stream(mcfg)
        g = torch.Generator().manual_seed(7)
        for p in vit.parameters():
            p.data.copy_(torch.randn(p.shape, generator=g))
        run = tmp_path / name
        (run / "final").mkdir(parents=True)
        (run / "config.json").write_text(json.dumps({"model": dataclasses.asdict(mcfg)}))
        save_file({f"encoder.visual.{k}": v.contiguous() for k, v in vit.state_dict().items()},
                  str(run / "final" / "model.safetensors"))
        return str(run), vit

    m = model("vision")
    tower = dict(image_size=SMOKE.image_size, patch_size=SMOKE.patch_size, depth=SMOKE.vision_depth,
                 width=SMOKE.vision_width, heads=SMOKE.vision_heads, positions="learned")
    run, vit = fake_run("fits", **tower)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    init_vision_tower(m, run)
    for k, v in vit.state_dict().items():
        assert torch.equal(m.vision.state_dict()[k], v) and torch.equal(m.target.encoder.state_dict()[k], v)
    assert all(torch.equal(v, before[k]) for k, v in m.state_dict().items()
               if not k.startswith(("vision.", "target.")))  # nothing else moves
    from predroute.policies.data import policy_data_paths, setup_policy

    cfg = smoke_cfg(interface="vision", init_vision=run)
    built, _ = setup_policy(cfg, policy_data_paths(cfg), tmp_path / "policy", True)  # the training path
    assert all(torch.equal(built.vision.state_dict()[k], v) for k, v in vit.state_dict().items())
    wide, _ = fake_run("wide", **{**tower, "width": 2 * SMOKE.vision_width, "heads": 2})
    with pytest.raises(UserError, match="does not fit the policy's vision tower"):
        init_vision_tower(model("none"), wide)


def test_a_frozen_tower_keeps_its_weights_while_the_rest_trains(tmp_path, cache):
    """--freeze-vision: after training the tower is the one the run started with, bit for bit (and, at the
    vision interface, its EMA target up to the momentum update's rounding), while the projections, prefix and expert moved; unfrozen, the same
    run moves the tower too."""
    start = build_policy(dataclasses.replace(SMOKE, interface="vision"), seed=0).state_dict()
    for freeze in (True, False):
        run = train(smoke_cfg(interface="vision", steps=3, freeze_vision=freeze), tmp_path / f"run_{freeze}")
        end = load_file(str(run / "final" / "model.safetensors"))
        tower = [k for k in end if k.startswith("vision.")]
        assert tower and all(k in start for k in tower)
        kept = [torch.equal(end[k], start[k]) for k in tower]
        assert all(kept) if freeze else not all(kept)
        target = [k for k in end if k.startswith("target.encoder.")]
        assert target and all(torch.allclose(end[k], start[k], rtol=1e-6, atol=1e-7) for k in target) == freeze
        # (the momentum update of a target equal to its online tower rounds, so not bit for bit there)
        moved = [k for k in end if k.startswith(("vision_proj", "expert")) and not torch.equal(end[k], start[k])]
        assert moved  # the rest of the policy trains either way
        assert load_config(run / "config.json").freeze_vision is freeze


def test_state_history_sampler_runner_memory_and_replan(tmp_path, cache):
    from predroute.policies.data import PolicySampler
    from predroute.policies.normalize import with_history

    run = train(smoke_cfg(interface="none", steps=2, state_history=2), tmp_path / "run")
    with pytest.raises(UserError, match="replan"):
        load_policy(run, replan=3)  # it reads the state 2 steps back, so it replans every 2
    policy = load_policy(run, replan=2)
    assert policy.model.state_proj.in_features == 14
    # the sampler: [state_t, state_t - state_{max(t - 2, 0)}], normalized
    from predroute.policies.data import load_policy_episodes, policy_data_paths
    from predroute.policies.normalize import compute_norm_stats
    from predroute.policies.tokenizer import WordTokenizer

    cfg = load_config(run / "config.json")
    eps = load_policy_episodes(policy_data_paths(cfg), cfg)[:2]
    sampler = PolicySampler(eps, cfg.model, WordTokenizer.fit([e.instruction for e in eps], 24, 512),
                            compute_norm_stats(eps))
    rows = np.array([[0, 0], [0, 1], [0, 5], [1, 7]])
    got = sampler.batch(rows)["state"]
    norm = sampler.states
    want = np.stack([with_history(norm[e][t], norm[e][max(t - 2, 0)]) for e, t in rows])
    np.testing.assert_array_equal(got, want)
    assert not got[0, 7:].any() and np.abs(got[2, 7:]).max() > 0  # no change at t = 0; a change at t = 5
    # the runner remembers each episode's previous state: a call at t=2 equals passing it explicitly
    x = batch(policy.model.cfg, b=2)
    s0, s2 = np.full((2, 7), 0.1, np.float32), np.full((2, 7), 0.3, np.float32)
    base = {"agentview": x["images"].numpy(), "wrist": x["wrist"].numpy(), "instruction": ["pick up the bowl"] * 2,
            "seed": np.array([5, 6])}
    policy.reset(base["seed"])
    policy.act({**base, "state": s0, "t": np.array([0, 0])})
    remembered = policy.act({**base, "state": s2, "t": np.array([2, 2])})
    explicit = load_policy(run, replan=2).act({**base, "state": s2, "state_before": s0, "t": np.array([2, 2])})
    np.testing.assert_array_equal(remembered, explicit)
    other = load_policy(run, replan=2).act({**base, "state": s2, "state_before": s2, "t": np.array([2, 2])})
    assert not np.array_equal(remembered, other)  # the model reads the change
    with pytest.raises(UserError, match="every 2 steps"):
        policy.act({**base, "state": s2, "t": np.array([5, 5])})
    policy.reset(base["seed"])
    with pytest.raises(UserError, match="without its state"):
        policy.act({**base, "state": s2, "t": np.array([4, 4])})
    with pytest.raises(UserError, match="state_history"):
        smoke_cfg(state_history=-1)
    # closed loop: the evaluator's rollout drives the memory; batched equals one episode at a time
    from predroute.eval.protocol import episode_seed
    from predroute.eval.runner import rollout
    from predroute.eval.tabletop import TabletopBatchEnv

    class Recording:  # the runner, keeping every chunk it returned under (episode seed, step)
        def __init__(self):
            self.inner, self.chunks = load_policy(run, replan=2), {}
            self.name, self.replan = "recording", 2

        def reset(self, seeds):
            self.inner.reset(seeds)

        def act(self, obs):
            out = self.inner.act(obs)
            self.chunks.update({(int(s), int(t)): c for s, t, c in zip(obs["seed"], obs["t"], out, strict=True)})
            return out

    seeds = [episode_seed(0, "object", t, 0) for t in (0, 1)]
    both = Recording()
    rollout(TabletopBatchEnv("object", "none", 32, True, max_steps=9), both, [0, 1], [0, 0], seeds)
    for task, seed in zip((0, 1), seeds, strict=True):
        alone = Recording()
        rollout(TabletopBatchEnv("object", "none", 32, True, max_steps=9), alone, [task], [0], [seed])
        assert sorted(t for s, t in alone.chunks) == [0, 2, 4, 6, 8]
        for key, chunk in alone.chunks.items():
            np.testing.assert_allclose(both.chunks[key], chunk, atol=1e-5)


def test_sincos_positions_encode_row_and_column_and_are_not_trained(tmp_path, cache):
    from predroute.models.vit import sincos_positions

    g, w = 4, 16
    table = sincos_positions(g, w)[0].view(g, g, w)  # (row, column, channel)
    half = w // 2
    for r in range(g):  # the first half is the row's alone, the second the column's alone
        assert torch.equal(table[r, :, :half], table[r, :1, :half].expand(g, half))
        assert torch.equal(table[:, r, half:], table[:1, r, half:].expand(g, half))
    assert len({tuple(v.tolist()) for v in table.view(-1, w)}) == g * g  # every patch its own code
    assert torch.allclose(table[2, 3, 0], torch.tensor(np.sin(2.0), dtype=torch.float32))  # frequency 1
    assert torch.allclose(table[2, 3, half + w // 4], torch.tensor(np.cos(3.0), dtype=torch.float32))

    m = model("none", vision_positions="sincos")
    assert m.vision.pos_embed is None and not any("pos" in k for k, _ in m.named_parameters())
    assert not any("pos_table" in k for k in m.state_dict())  # rebuilt, never saved
    b = batch(m.cfg)
    x = m.vision.embed(b["images"].permute(0, 3, 1, 2).float() / 255)
    y = m.vision.embed(b["images"].permute(0, 3, 1, 2).float() / 255) - m.vision.pos_table
    flat = model("none").vision  # same content, learned positions zeroed: the difference is the table
    flat.patch_embed.load_state_dict(m.vision.patch_embed.state_dict())
    with torch.no_grad():
        flat.pos_embed.zero_()
    assert torch.allclose(y, flat.embed(b["images"].permute(0, 3, 1, 2).float() / 255), atol=1e-6)
    assert not torch.allclose(x, y)

    run = train(smoke_cfg(interface="none", steps=2, vision_positions="sincos"), tmp_path / "run")
    runner = load_policy(run)  # rebuilt from the config: the same table, the same chunks
    assert torch.equal(runner.model.vision.pos_table, sincos_positions(SMOKE.image_size // SMOKE.patch_size,
                                                                       SMOKE.vision_width))
    with pytest.raises(UserError, match="vision_positions"):
        PolicyConfig(vision_positions="rope")


def test_image_size_flag_sets_both_cameras_and_the_demonstrations(tmp_path, monkeypatch):
    """`train policy --image-size S --patch-size p`: the tower reads S x S frames cut into p x p patches,
    and the generated demonstrations are rendered at S (data_size), so no frame is resized on reading."""
    import predroute.train.cli as train_cli

    seen = []
    monkeypatch.setattr(train_cli, "launch_runs", lambda runs, *args: seen.extend(runs) or [])
    train_cli.policy(preset="smoke", image_size=64, patch_size=16, out=tmp_path / "run")
    cfg = seen[0][0]
    assert (cfg.model.image_size, cfg.model.patch_size, cfg.data_size, cfg.model.num_patches) == (64, 16, 64, 16)
    train_cli.policy(preset="smoke", out=tmp_path / "plain")  # without the flags the preset holds
    assert (seen[1][0].model.image_size, seen[1][0].data_size) == (SMOKE.image_size, POLICY_PRESETS["smoke"].data_size)
    with pytest.raises(UserError, match="patch_size 24"):
        train_cli.policy(preset="smoke", image_size=64, patch_size=24, out=tmp_path / "bad")


def test_grasp_flag_reaches_the_demonstrations_and_the_evaluator_checks_it(tmp_path, monkeypatch):
    """`train policy --grasp centring` generates (and caches apart) demonstrations under that grasp rule;
    `--data` with it is refused; `eval policy` refuses a backend of another grasp rule."""
    import predroute.train.cli as train_cli
    import predroute.train.data as train_data
    from predroute.eval.evaluate import check_grasp
    from predroute.eval.protocol import load_backend
    from predroute.policies.data import policy_data_paths

    seen = []
    monkeypatch.setattr(train_cli, "launch_runs", lambda runs, *args: seen.extend(runs) or [])
    train_cli.policy(preset="smoke", grasp="centring", out=tmp_path / "run")
    cfg = seen[0][0]
    assert cfg.grasp == "centring"
    asked = []
    monkeypatch.setattr(train_data, "cached_tabletop", lambda *a, **k: asked.append(k) or tmp_path / "x.hdf5")
    policy_data_paths(cfg)
    assert asked and all(k["grasp"] == "centring" for k in asked)
    with pytest.raises(UserError, match="--grasp centring"):
        policy_data_paths(dataclasses.replace(cfg, data=str(tmp_path)))
    with pytest.raises(UserError, match="grasp"):
        dataclasses.replace(cfg, grasp="magnetic")
    run = tmp_path / "trained"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"grasp": "centring"}))
    check_grasp(str(run), load_backend("tabletop-centring"))  # the same rule: accepted
    with pytest.raises(UserError, match="--backend tabletop-centring"):
        check_grasp(str(run), load_backend("tabletop"))
    step = run / "checkpoints" / "step_0000002"
    step.mkdir(parents=True)
    with pytest.raises(UserError, match="--backend tabletop-centring"):  # a checkpoint: its run's config
        check_grasp(str(step), load_backend("tabletop"))
    (run / "config.json").write_text(json.dumps({}))  # runs from before the flag: strict
    check_grasp(str(run), load_backend("tabletop"))
    with pytest.raises(UserError, match="--backend tabletop\\b"):
        check_grasp(str(run), load_backend("tabletop-centring"))


def test_regression_action_loss_overfits_one_tiny_batch_and_reads_no_noise():
    """`action_loss="regression"`: the expert regresses the chunk (MSE) in one pass; the actions do not
    depend on the noise, and one tiny batch is fit."""
    m = model("none", time_conditioning="adanorm", action_loss="regression")
    x = batch(m.cfg, b=2)
    gen = torch.Generator().manual_seed(0)
    noise_a, noise_b = torch.randn(2, 4, 7, generator=gen), torch.randn(2, 4, 7, generator=gen)
    fit(m, x, 200)
    with torch.no_grad():
        a = m.sample_actions(x["images"], x["tokens"], x["state"], noise_a, x["wrist"])
        b = m.sample_actions(x["images"], x["tokens"], x["state"], noise_b, x["wrist"])
        assert torch.equal(a, b)
        assert (a - x["actions"]).pow(2).mean() < 0.01
        assert torch.allclose(m(**x)[0], (a - x["actions"]).pow(2).mean(), atol=1e-6)  # the loss is the chunk's MSE


def test_an_unknown_action_loss_is_refused():
    with pytest.raises(UserError, match="action_loss"):
        PolicyConfig(action_loss="diffusion")


def test_state_in_the_expert_is_read_by_the_actions_and_not_by_the_prefix():
    """state_site="expert" (pi0's layout): the prefix's keys and values do not depend on the state and the
    actions do; the state token reads the prefix and itself, never the action tokens; the suffix (state,
    then H actions) follows the prefix; the layout fits one tiny batch."""
    m = model("none", state_site="expert")
    x = batch(m.cfg)
    other = x["state"].flip(0)
    _, _, _, kv, valid, pos = m._encode(x["images"], x["tokens"], x["state"], x["wrist"])
    _, _, _, kv_other, _, _ = m._encode(x["images"], x["tokens"], other, x["wrist"])
    assert all(torch.equal(a, b) for layer, layer_other in zip(kv, kv_other, strict=True)
               for a, b in zip(layer, layer_other, strict=True))
    noise = torch.randn(3, 4, 7, generator=torch.Generator().manual_seed(0))
    acts = m.sample_actions(x["images"], x["tokens"], x["state"], noise, x["wrist"])
    assert (acts - m.sample_actions(x["images"], x["tokens"], other, noise, x["wrist"])).abs().max() > 1e-4
    assert pos[2].shape[1] == m.cfg.action_horizon + 1 and torch.equal(pos[2][:, 0], pos[0].max(dim=1).values + 1)
    # the state token's keys in every expert layer are the same whatever the noisy actions are
    rope, n = m._rope(pos[2]), valid.shape[1]
    keys = []
    with torch.no_grad():
        for a in (noise, noise + 1.0):
            joint = m.suffix_kv(kv, valid)
            m.run_suffix(a, torch.full((3,), 0.5), joint, rope, x["state"])
            keys.append([k.clone() for k in joint.k])
    assert all(torch.equal(a[:, :, n], b[:, :, n]) for a, b in zip(*keys, strict=True))
    assert not torch.equal(keys[0][-1][:, :, n + 1:], keys[1][-1][:, :, n + 1:])  # the actions' own keys move
    prefix_site = model("none")  # the contrast: pi0.5's prefix token is read by the prefix
    _, _, _, kv_p, _, _ = prefix_site._encode(x["images"], x["tokens"], x["state"], x["wrist"])
    _, _, _, kv_q, _, _ = prefix_site._encode(x["images"], x["tokens"], other, x["wrist"])
    assert not torch.equal(kv_p[-1][0], kv_q[-1][0])
    fitted = model("none", state_site="expert", action_loss="regression")
    fit(fitted, batch(fitted.cfg, b=2), 200)
    assert fitted(**batch(fitted.cfg, b=2))[0] < 0.01
    with pytest.raises(UserError, match="state_site"):
        PolicyConfig(state_site="suffix")


def test_a_blind_policy_has_no_tower_ignores_the_cameras_and_trains_through_the_loop(tmp_path, cache):
    m = model("none", blind=True)
    assert m.vision is None and not [name for name, _ in m.named_parameters() if name.startswith("vision")]
    x = batch(m.cfg)
    noise = torch.randn(3, 4, 7, generator=torch.Generator().manual_seed(0))
    acts = m.sample_actions(x["images"], x["tokens"], x["state"], noise, x["wrist"])
    assert torch.equal(acts, m.sample_actions(x["future"], x["tokens"], x["state"], noise, x["future"]))
    assert not torch.equal(acts, m.sample_actions(x["images"], x["tokens"], x["state"].flip(0), noise, x["wrist"]))
    _, valid, main, n_visual = m.embed_prefix(None, x["tokens"], x["state"])
    assert main is None and n_visual == 0 and torch.equal(valid.sum(1), (x["tokens"] != 0).sum(1) + 1)
    with pytest.raises(UserError, match="blind"):
        PolicyConfig(blind=True, interface="vision")
    with pytest.raises(UserError, match="blind"):
        smoke_cfg(blind=True, freeze_vision=True)
    run = train(smoke_cfg(blind=True, state_site="expert", steps=2), tmp_path / "run")
    assert not load_policy(run).wrist  # the evaluator renders no wrist camera for it
    for precision in ("fp32", "int8"):
        policy = load_policy(run, precision=precision)
        obs = {"agentview": x["images"].numpy(), "wrist": x["wrist"].numpy(), "state": np.zeros((3, 7), np.float32),
               "instruction": ["pick up the ketchup", "put the bowl on the plate", "zzz"],
               "seed": np.array([0, 1, 2]), "t": np.array([0, 5, 9])}
        assert policy.act(obs).shape == (3, 4, 7)


def test_blank_cameras_keep_the_tokens_and_drop_their_content():
    m = model("none", blank_cameras=True)
    x = batch(m.cfg)
    noise = torch.randn(3, 4, 7, generator=torch.Generator().manual_seed(0))
    acts = m.sample_actions(x["images"], x["tokens"], x["state"], noise, x["wrist"])
    assert torch.equal(acts, m.sample_actions(x["future"], x["tokens"], x["state"], noise, x["future"]))
    with pytest.raises(UserError, match="blank_cameras"):
        PolicyConfig(blank_cameras=True, interface="special16")
    seeing = model("none")  # the same weights without the switch read the frames
    assert not torch.equal(seeing.sample_actions(x["images"], x["tokens"], x["state"], noise, x["wrist"]),
                           seeing.sample_actions(x["future"], x["tokens"], x["state"], noise, x["future"]))


def test_cameras_off_at_inference_is_the_same_policy_without_its_camera_tokens(tmp_path, cache):
    m = model("none")
    x = batch(m.cfg)
    noise = torch.randn(3, 4, 7, generator=torch.Generator().manual_seed(0))
    off = torch.zeros(3, dtype=torch.bool)
    acts = m.sample_actions(x["images"], x["tokens"], x["state"], noise, x["wrist"], cameras=off)
    assert torch.equal(acts, m.sample_actions(x["future"], x["tokens"], x["state"], noise, x["future"], cameras=off))
    assert not torch.equal(acts, m.sample_actions(x["images"], x["tokens"], x["state"], noise, x["wrist"]))
    tower = m.vision.forward
    m.vision.forward = lambda *a, **k: pytest.fail("cameras off: the tower ran")
    assert torch.equal(acts, m.sample_actions(None, x["tokens"], x["state"], noise, None, cameras=off))  # no frames
    with pytest.raises(ValueError, match="cameras all False"):
        m.sample_actions(None, x["tokens"], x["state"], noise, None, cameras=torch.tensor([True, False, False]))
    m.vision.forward = tower
    # masked out, the camera tokens are no key and no rotary index: the blind policy with the same weights
    blind = model("none", blind=True)
    missing, unexpected = blind.load_state_dict(m.state_dict(), strict=False)
    assert not missing and unexpected and all(k.startswith("vision") for k in unexpected)
    torch.testing.assert_close(blind.sample_actions(x["images"], x["tokens"], x["state"], noise), acts,
                               rtol=0, atol=1e-5)
    one = torch.tensor([True, False, True])  # per sample: the kept ones read their frames as before
    mixed = m.sample_actions(x["images"], x["tokens"], x["state"], noise, x["wrist"], cameras=one)
    torch.testing.assert_close(mixed[1], acts[1], rtol=0, atol=1e-5)
    run = train(smoke_cfg(interface="none", steps=2), tmp_path / "run")
    policy = load_policy(run, cameras=False)
    obs = {"agentview": x["images"].numpy(), "wrist": x["wrist"].numpy(), "state": np.zeros((3, 7), np.float32),
           "instruction": ["pick up the ketchup", "put the bowl on the plate", "open the drawer"],
           "seed": np.array([0, 1, 2]), "t": np.array([0, 5, 9])}
    a = policy.act(obs)
    assert not policy.wrist  # the evaluator renders no wrist camera for it
    np.testing.assert_array_equal(a, policy.act({k: v for k, v in obs.items() if k != "wrist"}))
    assert not np.array_equal(a, load_policy(run).act(obs))
    blind_run = train(smoke_cfg(interface="none", blind=True, steps=1), tmp_path / "blind")
    with pytest.raises(UserError, match="blind"):
        load_policy(blind_run, cameras=False)


def test_camera_dropout_masks_a_share_of_samples_at_training_only():
    m = model("none", camera_dropout=0.5)
    x = batch(m.cfg, b=64, n_words=(5,))
    n_cam = 2 * m.cfg.num_patches
    m.train()
    torch.manual_seed(0)
    _, _, _, kv, valid, pos = m._encode(x["images"], x["tokens"], x["state"], x["wrist"])
    seen = valid[:, :n_cam]
    assert torch.equal(seen.all(1), seen.any(1))  # a sample keeps both cameras or neither
    dropped = ~seen[:, 0]
    assert 16 < int(dropped.sum()) < 48
    assert torch.equal(pos[0][dropped, n_cam], torch.zeros(int(dropped.sum()), dtype=pos[0].dtype))  # words start at 0
    torch.manual_seed(0)  # the same draw: dropped samples' language keys do not see the frames, kept ones' do
    other = m._encode(x["future"], x["tokens"], x["state"], x["future"])[3]
    k, k_other = kv[-1][0][:, :, n_cam:], other[-1][0][:, :, n_cam:]
    assert torch.equal(k[dropped], k_other[dropped]) and not torch.equal(k[~dropped], k_other[~dropped])
    m.eval()
    assert m._encode(x["images"], x["tokens"], x["state"], x["wrist"])[4][:, :n_cam].all()
    with pytest.raises(UserError, match="camera_dropout"):
        PolicyConfig(camera_dropout=0.5, interface="vision")
    with pytest.raises(UserError, match="camera_dropout"):
        PolicyConfig(camera_dropout=1.0)


def test_body_features_are_offsets_from_the_grip_point_padded_with_a_presence_flag():
    from predroute.policies.config import BODIES, BODY_SCALE
    from predroute.policies.normalize import body_features

    centers = np.array([[[0.1, 0.2, 0.3], [0.0, -0.1, 0.05]]])  # (T=1, K=2, 3)
    eef = np.array([[0.1, 0.0, 0.25]])
    f = body_features(centers, eef).reshape(1, BODIES, 4)
    np.testing.assert_allclose(f[0, 0], [0.0, 0.2 / BODY_SCALE, 0.05 / BODY_SCALE, 1.0], atol=1e-6)
    np.testing.assert_allclose(f[0, 1], [-0.1 / BODY_SCALE, -0.1 / BODY_SCALE, -0.2 / BODY_SCALE, 1.0], atol=1e-6)
    assert not f[0, 2:].any()  # absent bodies: zeros, flag 0
    assert body_features(centers[0], eef[0]).shape == (BODIES * 4,)
    with pytest.raises(UserError, match="bodies"):
        body_features(np.zeros((BODIES + 1, 3)), np.zeros(3))
    assert PolicyConfig(privileged=True, state_history=2).state_inputs == 14 + BODIES * 4


def test_a_privileged_policy_reads_the_bodies_from_gt_in_training_and_from_obs_at_inference(tmp_path, cache):
    from predroute.data.hdf5 import read_episodes
    from predroute.policies.data import PolicySampler, check_ground_truth, policy_data_paths
    from predroute.policies.normalize import body_features, load_norm_stats

    cfg = smoke_cfg(privileged=True, blind=True, steps=2)
    run = train(cfg, tmp_path / "run")
    episodes = read_episodes(policy_data_paths(cfg)[0], image_size=32, wrist=True)
    sampler = PolicySampler(episodes, cfg.model, WordTokenizer.load(run), load_norm_stats(run), seed=0)
    clips = np.array([[0, 0], [0, 7], [len(episodes) - 1, 3]])
    state = sampler.batch(clips)["state"]
    assert state.shape == (3, cfg.model.state_inputs)
    for row, (e, t) in zip(state, clips, strict=True):
        gt = episodes[e].gt
        want = body_features(gt.object_pos[t].astype(np.float64), gt.eef_pos[t].astype(np.float64))  # as the simulator's
        np.testing.assert_array_equal(row[7:], want)
    bare = [dataclasses.replace(ep, gt=None) for ep in episodes[:1]]
    with pytest.raises(UserError, match="episode 0 has no ground truth"):
        check_ground_truth(bare, [tmp_path / "official.hdf5"])

    policy = load_policy(run)
    assert policy.privileged and not load_policy(train(smoke_cfg(blind=True, steps=1), tmp_path / "plain")).privileged
    state = np.stack([episodes[0].state[0], episodes[-1].state[0]]).astype(np.float32)  # in the training range
    obs = {"agentview": np.zeros((2, 32, 32, 3), np.uint8), "state": state,
           "instruction": ["pick up the ketchup", "zzz"], "seed": np.array([0, 1]), "t": np.array([0, 0])}
    with pytest.raises(UserError, match="--privileged True"):
        policy.act(obs)  # `predroute eval policy` never hands it the bodies
    with pytest.raises(UserError, match="bodies"):
        policy.act({**obs, "bodies": np.zeros((2, 5), np.float32)})
    bodies = np.stack([body_features(gt.object_pos[0], gt.eef_pos[0]) for gt in (episodes[0].gt, episodes[-1].gt)])
    a = policy.act({**obs, "bodies": bodies})
    b = policy.act({**obs, "bodies": bodies[::-1].copy()})
    assert a.shape == (2, 4, 7) and not np.allclose(a, b)  # the actions read the bodies
    np.testing.assert_allclose(a[0], policy.act({k: v[:1] for k, v in {**obs, "bodies": bodies}.items()})[0], atol=1e-5)
