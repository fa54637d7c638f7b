"""benchmarks/policy_privileged.py's MLP policy samples its flow chunks from the VLA runner's noise draws."""

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from predroute.policies.normalize import normalizers
from predroute.policies.runner import episode_noise

spec = importlib.util.spec_from_file_location("policy_privileged",
                                              Path(__file__).parents[1] / "benchmarks" / "policy_privileged.py")
priv = importlib.util.module_from_spec(spec)
spec.loader.exec_module(priv)


def test_flow_mlp_starts_from_the_runners_episode_noise():
    torch.manual_seed(0)
    net = priv.build("blind", width=16, objective="flow")
    with torch.no_grad():  # a zero velocity: ten Euler steps return the starting noise itself
        net[-1].weight.zero_()
        net[-1].bias.zero_()
    episode = SimpleNamespace(world=SimpleNamespace(eef=np.zeros(3), centers=lambda: np.zeros((2, 3))))
    env = SimpleNamespace(privileged=lambda: [episode, episode, episode], suite="goal", tasks=[0, 3, 5])
    stats = {"actions": {"q01": [-2.0] * 7, "q99": [1.0] * 7}, "state": {"q01": [-1.0] * 7, "q99": [1.0] * 7}}
    policy = priv.MLPPolicy(env, net, stats, "blind")
    policy.offsets = [np.zeros((2, 3))] * 3
    obs = {"state": np.zeros((2, 7), np.float32), "index": [2, 0], "seed": np.array([11, 7]), "t": np.array([8, 0])}
    chunk = policy.act(obs)
    want = normalizers(stats)[0].inverse(episode_noise(obs["seed"], obs["t"], (priv.HORIZON, 7)).numpy())
    assert chunk.shape == (2, priv.HORIZON, 7)
    np.testing.assert_allclose(chunk, want, rtol=0, atol=1e-6)
    # another episode's seed or step draws other noise
    other = policy.act({**obs, "t": np.array([16, 0])})
    assert not np.allclose(other[0], chunk[0]) and np.allclose(other[1], chunk[1])


def test_vla_with_bodies_hands_the_simulators_bodies_plus_the_belief_offsets_to_the_runner():
    from predroute.policies.normalize import body_features

    centers = [np.array([[0.1, 0.0, 0.0], [0.2, 0.1, 0.0]]), np.array([[0.0, 0.3, 0.0], [0.1, 0.1, 0.1]])]
    eps = [SimpleNamespace(world=SimpleNamespace(eef=np.array([0.0, 0.0, 0.2]), centers=lambda c=c: c)) for c in centers]
    env = SimpleNamespace(privileged=lambda: eps)
    seen = {}

    class Runner:
        name, image_size, wrist, replan = "oracle", None, False, 8

        def reset(self, seeds):
            seen["reset"] = list(seeds)

        def act(self, obs):
            seen["bodies"] = obs["bodies"]
            return np.zeros((len(obs["bodies"]), 16, 7), np.float32)

    policy = priv.VLAWithBodies(env, Runner(), error=0.01)
    assert policy.name == "oracle-err10mm" and policy.replan == 8
    policy.offsets = [np.full((2, 3), 0.01), np.zeros((2, 3))]  # as reset draws them from the episode seeds
    policy.act({"index": [1, 0]})
    want = np.stack([body_features(centers[1], eps[1].world.eef), body_features(centers[0] + 0.01, eps[0].world.eef)])
    np.testing.assert_array_equal(seen["bodies"], want)


def test_vla_curve_evaluates_every_checkpoint_of_an_oracle_run_with_the_bodies(tmp_path, monkeypatch):
    import dataclasses
    import json

    from predroute.train.loop import train
    from predroute.train.presets import POLICY_PRESETS

    monkeypatch.setenv("PREDROUTE_CACHE", str(tmp_path / "cache"))
    cfg = POLICY_PRESETS["smoke"]
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, privileged=True, blind=True), steps=4,
                              checkpoint_every=2, keep_checkpoints=4)
    run = train(cfg, tmp_path / "run")
    handed = []
    real = priv.VLAWithBodies.act
    monkeypatch.setattr(priv.VLAWithBodies, "act", lambda self, obs: handed.append(len(obs["index"])) or real(self, obs))
    curve = priv.vla_curve(run, 0.0, tmp_path / "out", ["object"], trials=1, seed=0)
    assert [p["step"] for p in curve["points"]] == [2, 4] and handed  # every point, through the bodies
    written = json.loads((tmp_path / "out" / "vla-run" / "curve_0mm" / "curve.json").read_text())
    assert written["points"] == json.loads(json.dumps(curve["points"]))
    plain = train(dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, privileged=False), steps=1),
                  tmp_path / "plain")
    try:
        priv.oracle_factory(plain, 0.0)
    except SystemExit as err:
        assert "--privileged True" in str(err)
    else:
        raise AssertionError("a run without --privileged was accepted")


def test_mlp_features_keep_their_float32_arithmetic_on_float32_ground_truth():
    rng = np.random.default_rng(0)
    centers = rng.uniform(-0.3, 0.3, (5, 3)).astype(np.float32)
    eef = rng.uniform(-0.3, 0.3, 3).astype(np.float32)
    row = priv.features("privileged", np.zeros(7, np.float32), eef, centers, 3)
    rel = np.zeros((7, 4), np.float32)
    rel[:5, :3] = (centers - eef) / 0.1  # float32 throughout, as the committed MLP runs computed it
    rel[:5, 3] = 1
    np.testing.assert_array_equal(row[47:], rel.ravel())
    wide = priv.features("privileged", np.zeros(7, np.float32), eef.astype(np.float64), centers.astype(np.float64), 3)
    assert not np.array_equal(wide[47:], row[47:])  # float64 arithmetic rounds differently: the dtype matters
