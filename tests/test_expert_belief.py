"""The expert planning from wrong positions (issue 13's precision measurement): a zero error is the
expert itself, the error moves where it grasps by exactly the belief, blind believes the task means,
sizes are paired, and `--policy expert:ERROR` runs through the evaluator."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from predroute.data.tabletop import ScriptedExpert, TabletopEnv
from predroute.data.tabletop.expert import belief_offset
from predroute.errors import UserError
from predroute.eval import baselines
from predroute.eval.evaluate import evaluate, make_config


def _episode(suite, task, seed, belief=None, steps=470):
    env = TabletopEnv(suite, task, size=32)
    env.reset(seed)
    expert = ScriptedExpert(env.scene, seed, belief=belief)
    actions, first_close, success = [], None, False
    for _ in range(steps):
        a = expert.act(env.world)
        if first_close is None and a[6] > 0:
            first_close = env.world.eef.copy()
        actions.append(a)
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            success = bool(term)
            break
    return env, expert, np.stack(actions), first_close, success


def test_zero_belief_error_is_the_expert_bit_for_bit():
    _, _, plain, _, ok = _episode("spatial", 3, 11)
    env = TabletopEnv("spatial", 3, size=32)
    env.reset(11)
    _, _, zero, _, ok0 = _episode("spatial", 3, 11, belief=belief_offset(env.scene, 11, 0.0))
    assert ok and ok0 and np.array_equal(plain, zero)


def test_the_grasp_moves_by_the_belief():
    env = TabletopEnv("object", 2, size=32)
    env.reset(5)
    target = env.scene.goals[0].obj
    true_xy = env.world.base[target, :2].copy()
    _, expert, _, close, ok = _episode("object", 2, 5)
    assert ok
    off = np.zeros((len(env.scene.bodies), 2))
    off[target] = [0.03, -0.02]  # 3.6 cm: far outside the grip
    _, expert_b, _, close_b, ok_b = _episode("object", 2, 5, belief=off)
    aim = true_xy + expert.grasp_off[0]
    assert np.linalg.norm(close[:2] - aim) < 0.004  # the expert closes where it means to
    assert np.linalg.norm(close_b[:2] - (aim + off[target])) < 0.004  # ... and with a belief, where it believes
    assert not ok_b  # its retries share the wrong belief


def test_blind_believes_the_task_means_and_sizes_are_paired():
    env = TabletopEnv("goal", 6, size=32)
    env.reset(9)
    blind = belief_offset(env.scene, 9, "blind")
    assert np.allclose(env.scene.xy + blind, env.scene.means)
    one, two = belief_offset(env.scene, 9, 0.01), belief_offset(env.scene, 9, 0.02)
    assert one.shape == (len(env.scene.bodies), 2) and np.array_equal(2 * one, two) and np.abs(one).max() > 0
    assert not np.array_equal(one, belief_offset(env.scene, 10, 0.01))  # each episode its own draw
    with pytest.raises(ValueError, match="belief"):
        ScriptedExpert(env.scene, 9, belief=np.zeros((1, 2)))


def test_policy_spec_is_parsed_and_runs_through_the_evaluator(tmp_path):
    assert baselines.scripted("expert") == ("expert", None)
    assert baselines.scripted("expert:0.01") == ("expert", 0.01)
    assert baselines.scripted("expert:blind") == ("expert", "blind")
    assert baselines.scripted("runs/policy") is None
    for bad in ("expert:1cm", "expert:-0.01", "expert:2"):
        with pytest.raises(UserError, match="--policy expert:"):
            baselines.scripted(bad)

    def cfg(policy):
        return make_config(run=None, policy=policy, suites=("object",), conditions=("none",), trials=2, seed=0,
                           replan=None, backend="tabletop", batch=0, videos=0)

    exact = evaluate(cfg("expert"), tmp_path / "expert")
    zero = evaluate(cfg("expert:0"), tmp_path / "zero")
    far = evaluate(cfg("expert:0.05"), tmp_path / "far")
    assert exact["success"] == zero["success"] == {"object": {"none": 100.0}}
    assert far["success"]["object"]["none"] <= 30.0  # 5 cm per axis: almost every grasp misses
    assert "expert:0.05" in (tmp_path / "far" / "table_d1.md").read_text()


def _bench():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "expert_precision.py"
    spec = importlib.util.spec_from_file_location("expert_precision", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["expert_precision"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_crossing_interpolates_where_success_falls_below_80():
    bench = _bench()
    assert bench.crossing([0, 10, 20], [100, 90, 70]) == pytest.approx(15.0)
    assert bench.crossing([0, 10], [100, 85]) is None
    assert bench.crossing([0, 10], [70, 50]) == 0
