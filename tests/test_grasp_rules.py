"""The world's two grasp rules: `strict` (the scenes' default) takes a body only when it is within a
few millimetres of the fingers' centre line; `centring` pushes an off-centre body between the open
fingers to the centre line as they close, and takes it."""

from __future__ import annotations

import numpy as np
import pytest

from predroute.data.tabletop import TabletopEnv
from predroute.data.tabletop.objects import CATALOG
from predroute.data.tabletop.world import MAX_WIDTH, World
from predroute.errors import UserError

CLOSE = np.array([0, 0, 0, 0, 0, 0, 1.0])


def world(offset_x: float, offset_y: float = 0.0, rule: str = "strict", name: str = "cream_cheese") -> World:
    body = CATALOG[name]
    base = np.array([[0.0, 0.0, 0.0]])
    eef = np.array([offset_x, offset_y, 0.5 * body.height])  # the grip point at the body's mid-height
    return World([body], base, eef, [(0, 0)], grasp=rule)


def close(w: World, steps: int = 8) -> list[float]:
    xs = []
    for _ in range(steps):
        w.step(CLOSE)
        xs.append(float(w.base[0, 0]))
    return xs


def test_centred_body_is_taken_under_both_rules():
    for rule in ("strict", "centring"):
        w = world(0.0, rule=rule)
        close(w)
        assert w.grasped == 0, rule


def test_an_off_centre_body_is_pushed_to_the_centre_line_and_taken_only_when_centring():
    body = CATALOG["cream_cheese"]
    off = 0.012  # 1.2 cm across the fingers: wholly between them (room MAX_WIDTH / 2 - hx = 1.4 cm)
    assert off < MAX_WIDTH / 2 - body.hx
    strict = world(off)
    close(strict)
    assert strict.grasped == -1 and strict.base[0, 0] == 0.0  # strict: the fingers close past it, nothing moves
    w = world(off, rule="centring")
    xs = close(w)
    assert w.grasped == 0
    assert abs(w.base[0, 0] - w.eef[0]) < 1e-9  # held on the centre line
    path = np.abs(np.array(xs) - w.eef[0])
    assert np.all(np.diff(path) <= 1e-12)  # pushed monotonically towards the centre line, never past it
    assert 0 < path[0] < off  # the first step that meets it moves it part of the way


def test_centring_does_not_take_a_body_outside_the_open_fingers_or_beside_the_pads():
    body = CATALOG["cream_cheese"]
    w = world(MAX_WIDTH / 2 - body.hx + 0.008, rule="centring")  # its edge under a finger
    close(w)
    assert w.grasped == -1 and w.base[0, 0] == 0.0
    w = world(0.0, body.hy * 0.8 + 0.01, rule="centring")  # off along the pads
    close(w)
    assert w.grasped == -1


def test_grasp_rule_is_checked_and_the_backend_of_each_rule_builds_its_worlds():
    with pytest.raises(ValueError, match="grasp"):
        world(0.0, rule="magnetic")
    with pytest.raises(UserError, match="grasp"):
        TabletopEnv("object", 0, size=32, grasp="magnetic")
    from predroute.eval.protocol import load_backend

    for name, rule in (("tabletop", "strict"), ("tabletop-centring", "centring")):
        env = load_backend(name).make("object", "none", 32, False)
        env.reset(np.array([0]), np.array([0]), np.array([3]))
        assert env.privileged()[0].world.grasp_rule == rule


def test_generated_data_records_its_grasp_rule_and_caches_apart(tmp_path):
    from predroute.cli import main
    from predroute.data.hdf5 import read_episodes
    from predroute.data.tabletop import generate_episode
    from predroute.train.data import tabletop_cache_path

    strict, centring = generate_episode("object", 1, 5, size=16), generate_episode("object", 1, 5, size=16,
                                                                                 grasp="centring")
    assert "grasp" not in strict.meta and centring.meta["grasp"] == "centring"
    assert tabletop_cache_path("object", 10, 64, 0) != tabletop_cache_path("object", 10, 64, 0, grasp="centring")
    assert tabletop_cache_path("object", 10, 64, 0) == tabletop_cache_path("object", 10, 64, 0, grasp="strict")
    out = tmp_path / "c.hdf5"
    assert main(["data", "generate", "--suite", "object", "--episodes", "2", "--size", "16", "--grasp", "centring",
                 "--out", str(out)]) == 0
    assert all(ep.meta["grasp"] == "centring" for ep in read_episodes(out))
    assert main(["data", "generate", "--episodes", "1", "--size", "16", "--grasp", "magnetic",
                 "--out", str(tmp_path / "m.hdf5")]) != 0
    assert not (tmp_path / "m.hdf5").exists()


def test_centring_holds_a_body_the_fingers_touch_while_the_gripper_drifts():
    """The demonstrations' expert closes with a little action noise: a body already between touching
    fingers must stay taken when the gripper moves a millimetre sideways (the black bowl, whose width
    equals an opening of the closing sequence, up to rounding)."""
    for drift in (-0.001, 0.001):
        w = world(0.003, rule="centring", name="black_bowl")
        for _ in range(6):
            w.step(np.array([drift / 0.05, 0, 0, 0, 0, 0, 1.0]))
        assert w.grasped == 0, drift


def test_the_expert_succeeds_under_the_centring_rule_in_every_suite():
    from predroute.data.tabletop import SUITES, generate_episode

    for suite in SUITES:
        for task in range(0, len(SUITES[suite]), 3):
            ep = generate_episode(suite, task, 11 + task, size=16, grasp="centring")
            assert ep.meta["success"], (suite, task)
