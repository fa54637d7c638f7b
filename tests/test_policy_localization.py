"""benchmarks/policy_localization.py: its targets are the ground truth it names, its split holds whole
episodes out, and its slope tells an encoder that follows the target from one that does not."""

import argparse
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from predroute.data.tabletop import SUITES
from predroute.train.data import generate_tabletop

spec = importlib.util.spec_from_file_location("policy_localization",
                                              Path(__file__).parents[1] / "benchmarks" / "policy_localization.py")
loc = importlib.util.module_from_spec(spec)
spec.loader.exec_module(loc)


@pytest.fixture(scope="module")
def episodes():
    return [("object", i, ep) for i, ep in enumerate(generate_tabletop("object", 10, 16, 0, wrist=True))]


def test_targets_are_the_placement_offset_and_the_gripper_relative_position(episodes):
    frames, y, ep, task = loc.localization_set(episodes, [0] * len(episodes), "offset", "main")
    assert frames.dtype == np.uint8 and frames.shape[1:] == (16, 16, 3) and len(frames) == len(y) == len(ep)
    for i, (_, _, e) in enumerate(episodes):
        k = e.gt.target_index
        offset = (e.gt.object_pos[0, k, :2] - np.asarray(SUITES["object"][e.task_id].means)[k]) * 100
        assert np.allclose(y[ep == i], offset, atol=1e-5)  # one offset per episode, in cm
        assert np.all(task[ep == i] == e.task_id)
    assert np.std(y[:, 0]) > 0.5  # placements really vary (2 cm per axis)

    frames, rel, ep, _ = loc.localization_set(episodes, [0] * len(episodes), "relative", "wrist")
    e = episodes[3][2]
    ts = np.arange(0, int(0.4 * len(e)), 4)
    k = e.gt.target_index
    assert np.allclose(rel[ep == 3], (e.gt.object_pos[ts, k, :2] - e.gt.eef_pos[ts, :2])[: (ep == 3).sum()] * 100,
                       atol=1e-4)
    assert np.array_equal(frames[ep == 3][0], e.wrist[0])
    with pytest.raises(ValueError, match="target"):
        loc.localization_set(episodes, [0] * len(episodes), "speed", "main")
    _, _, late, _ = loc.localization_set(episodes, [0] * len(episodes), "offset", "main", (0.2, 0.4))
    assert 0 < len(late) < len(ep)  # a later, shorter window
    with pytest.raises(ValueError, match="window"):
        loc.localization_set(episodes, [0] * len(episodes), "offset", "main", (0.5, 0.2))


def test_scene_placements_are_independent_and_their_offsets_are_the_ground_truth():
    from predroute.data.tabletop.env import TabletopEnv

    frames, y, index, task = loc.scene_set("object", 5, 16, "offset", "main", first=20, seed=0)
    assert frames.shape == (50, 16, 16, 3) and frames.dtype == np.uint8
    assert np.array_equal(index, np.tile(np.arange(5), 10)) and np.array_equal(task, np.repeat(np.arange(20, 30), 5))
    env = TabletopEnv("object", 3, size=16)
    obs = env.reset(loc.scene_seed(0, 3, 2))
    k = env.scene.goals[0].obj
    row = 3 * 5 + 2
    assert np.array_equal(frames[row], obs["agentview"])
    assert np.allclose(y[row], (env.ground_truth()["object_pos"][k, :2] - np.asarray(env.task.means)[k]) * 100,
                       atol=1e-4)
    assert len({tuple(r) for r in np.round(y, 4)}) == len(y)  # every frame its own placement
    assert loc.scene_seed(0, 0, 0) > 2**32  # never a demonstration's episode seed (uint32)
    _, rel, _, _ = loc.scene_set("object", 5, 16, "relative", "wrist")
    assert not np.allclose(rel, y)
    with pytest.raises(ValueError, match="scenes"):
        loc.scene_set("object", 4, 16, "offset", "main")


def test_a_saved_tower_is_what_the_policy_starts_from(tmp_path):
    import torch

    from predroute.models.config import load_visual_stream, visual_stream
    from predroute.policies.model import build_policy, init_vision_tower
    from predroute.train.presets import get_policy_preset

    torch.manual_seed(0)
    net = loc.build_encoder("vit", 3, 64, 8)
    reference = visual_stream(loc.tower_config(64, 8))
    assert {k: v.shape for k, v in net.enc.state_dict().items()} == \
        {k: v.shape for k, v in reference.state_dict().items()}
    loc.save_tower(net.enc, 64, 8, tmp_path / "tower")
    loaded = load_visual_stream(tmp_path / "tower")
    x = torch.rand(2, 3, 64, 64)
    assert torch.equal(loaded(x), net.enc(x))
    policy = build_policy(get_policy_preset("cpu").model, seed=0)
    assert not torch.equal(policy.vision.pos_embed, net.enc.pos_embed)
    init_vision_tower(policy, tmp_path / "tower")
    for k, v in net.enc.state_dict().items():
        assert torch.equal(policy.vision.state_dict()[k], v), k


def test_a_frozen_probe_reads_the_policy_tower_it_is_given(tmp_path):
    """--init-tower takes a policy run's own tower bit for bit, and --freeze-tower trains the readout alone
    on that tower's tokens: the same frames through the loaded tower give the probe's inputs."""
    import dataclasses

    import torch
    from safetensors.torch import save_model

    from predroute.io import atomic_json
    from predroute.policies.model import build_policy
    from predroute.train.presets import get_policy_preset, save_config

    cfg = get_policy_preset("cpu")
    run = tmp_path / "policy"
    (run / "final").mkdir(parents=True)
    save_config(dataclasses.replace(cfg, seed=3), run / "config.json")
    atomic_json(run / "norm_stats.json", {})
    policy = build_policy(cfg.model, seed=3)
    save_model(policy, str(run / "final" / "model.safetensors"))
    weights = loc.tower_weights(str(run))
    assert weights.keys() == policy.vision.state_dict().keys()
    assert all(torch.equal(v, policy.vision.state_dict()[k]) for k, v in weights.items())
    fresh = loc.build_encoder("vit", 10, 64, 8).enc
    assert not torch.equal(fresh.pos_embed, policy.vision.pos_embed)  # so the load below is what makes them equal
    loc.save_tower(policy.vision, 64, 8, tmp_path / "tower")
    assert all(torch.equal(v, weights[k]) for k, v in loc.tower_weights(str(tmp_path / "tower")).items())
    # --by-step places a finished run's tower at its last step, a checkpoint's at its own, a saved tower nowhere
    assert loc.tower_step(str(run)) == cfg.steps
    assert loc.tower_step(str(run / "checkpoints" / "step_0000500")) == 500
    assert loc.tower_step(str(tmp_path / "tower")) is None

    args = argparse.Namespace(suites=["object"], scenes=5, encoder="vit", camera="main", target="offset", size=64,
                              patch=8, steps=3, batch=4, lr=1e-3, eval_every=3, seed=0, window=[0.0, 0.4],
                              init_tower=str(run), freeze_tower=True)
    seen = []
    original = loc.build_encoder

    def spy(*a, **k):
        net = original(*a, **k)
        seen.append(net)
        return net

    loc.build_encoder = spy
    try:
        result = loc.run(args)
    finally:
        loc.build_encoder = original
    net = seen[0]
    assert isinstance(net.enc, torch.nn.Identity)  # the tower ran once, before training
    assert result["curve"][-1]["step"] == 3 and np.isfinite(result["curve"][-1]["test_rmse_cm"])
    frames, y, index, task = loc.scene_set("object", 5, 64, "offset", "main")
    test = loc.held_out(index)
    x = torch.from_numpy(frames[test]).permute(0, 3, 1, 2).float() / 255
    with torch.no_grad():  # the readout, on the policy's own tower's tokens, scores what the run scored
        pred = net.eval()(policy.vision.eval()(x), torch.from_numpy(task[test]).long()).numpy()
    assert np.sqrt(((pred - y[test]) ** 2).mean()) == pytest.approx(result["curve"][-1]["test_rmse_cm"], rel=1e-5)


def test_pixel_scale_recovers_a_planted_projection(episodes):
    """Object centres drawn by a known linear camera: the fit returns its pixels per metre."""
    import copy

    planted = []
    for suite, i, ep in episodes:
        ep = copy.deepcopy(ep)
        xy = ep.gt.object_pos[0, :, :2]
        ep.gt.object_centers_px[0] = np.stack([80.0 * xy[:, 0] + 3.0, -50.0 * xy[:, 1] + 30.0], 1)
        planted.append((suite, i, ep))
    assert np.allclose(loc.pixel_scale(planted), [[80.0, 0.0], [0.0, -50.0]], atol=1e-3)


def test_held_out_episodes_never_train_and_the_slope_scores_following():
    ep = np.repeat(np.arange(10), 3)
    test = loc.held_out(ep)
    assert set(ep[test]) == {4, 9} and not set(ep[test]) & set(ep[~test])
    y = np.random.default_rng(0).normal(size=(50, 2))
    assert loc.slope(y + 3.0, y) == pytest.approx(1.0)  # follows (a constant bias does not count)
    assert loc.slope(np.zeros_like(y) + 0.2, y) == pytest.approx(0.0)  # blind
    assert loc.slope(-0.5 * y, y) == pytest.approx(-0.5)


def test_a_short_run_writes_its_curve(tmp_path, monkeypatch):
    monkeypatch.setenv("PREDROUTE_CACHE", str(tmp_path / "cache"))
    args = argparse.Namespace(suites=["object"], demos_per_task=1, encoder="cnn", camera="main", target="offset",
                              size=32, patch=8, steps=2, batch=4, lr=1e-3, eval_every=1, seed=0, window=[0.0, 0.4])
    result = loc.run(args)
    assert [p["step"] for p in result["curve"]] == [1, 2]
    assert result["blind_rmse_cm"] > 0 and all(np.isfinite(p["test_rmse_cm"]) for p in result["curve"])
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "localization.json").write_text(json.dumps(result))
    table = loc.summarize([str(tmp_path / "r" / "localization.json")])
    assert "| r | cnn | main, 32 | offset | 1 | 2 |" in table
    loc.plot([str(tmp_path / "r" / "localization.json")], str(tmp_path / "curves.png"))
    assert (tmp_path / "curves.png").stat().st_size > 1000


def test_frozen_probes_of_checkpoints_are_grouped_by_run_and_ordered_by_step(tmp_path):
    """--by-step reads only frozen probes: a checkpoint's goes to its run at its step (steps in order, however
    the files come), any other frozen tower is a reference line, and an unfrozen run is left out."""
    def probe(name, init, rmse, frozen=True, **extra):
        folder = tmp_path / name
        folder.mkdir()
        args = {"init_tower": init, "freeze_tower": frozen}
        (folder / "localization.json").write_text(json.dumps(
            {"args": args, "blind_rmse_cm": 2.0, "curve": [{"step": 10, "test_rmse_cm": 9.0}, {"step": 20, "test_rmse_cm": rmse}],
             **extra}))
        return str(folder / "localization.json")

    files = [probe("a", "/r/tower-vision/checkpoints/step_2000", 1.2), probe("b", "/r/tower-vision/checkpoints/step_500", 1.0),
             probe("c", "/r/tower-none/checkpoints/step_1000", 1.6), probe("d", "/r/tower-loc4-8k", 1.0),
             probe("e", None, 1.4), probe("f", "/r/tower-none/checkpoints/step_4000", 0.2, frozen=False),
             probe("g", "/r/tower-vision", 1.4, tower_step=4000)]  # a finished run's final weights, at its last step
    runs, refs = loc.tower_curves(files)
    assert runs == {"tower-none": [(1000, 0.8)], "tower-vision": [(500, 0.5), (2000, 0.6), (4000, 0.7)]}
    assert refs == [("tower-loc4-8k", 0.5), ("random tower", 0.7)]
    loc.plot_by_step(files, str(tmp_path / "towers.png"))
    assert (tmp_path / "towers.png").stat().st_size > 1000
