"""benchmarks/policy_failures.py measures where a policy starts to descend: against the target, and
against a blind descent on the task's mean placement. Two scripted stand-ins pin the geometry down."""

import importlib.util
import json
from pathlib import Path

import numpy as np

from predroute.data.tabletop import TabletopEnv
from predroute.data.tabletop.world import MAX_DELTA

spec = importlib.util.spec_from_file_location("policy_failures",
                                              Path(__file__).parents[1] / "benchmarks" / "policy_failures.py")
failures = importlib.util.module_from_spec(spec)
spec.loader.exec_module(failures)


class Goto:
    """A "policy" that flies to (x, y) at a hover height, then descends there, gripper open."""

    image_size, wrist, replan = 16, False, 1

    def __init__(self, xy, top: float):
        self.xy, self.top = np.asarray(xy, np.float64), top

    def act(self, batch):
        eef = batch["state"][0, :3].astype(np.float64)
        d = np.r_[self.xy - eef[:2], 0.0]
        if np.linalg.norm(d[:2]) > 0.002:
            d[2] = self.top + 0.05 - eef[2]
        else:
            d[2] = -0.01
        step = d * min(1.0, 0.01 / max(np.linalg.norm(d), 1e-9))
        a = np.zeros((1, 16, 7), np.float32)
        a[0, :, :3] = step / MAX_DELTA
        a[0, :, 6] = -1.0
        return a


def test_descent_point_of_a_sighted_and_a_blind_stand_in(tmp_path):
    suite, task, seed = "object", 2, 11
    env = TabletopEnv(suite, task, 16)
    env.reset(seed)
    k = env.scene.goals[0].obj
    centre, top = env.world.centers()[k][:2], env.world.base[k][2] + env.world.bodies[k].height
    mean = np.asarray(env.task.means[k])
    offset = np.linalg.norm(centre - mean) * 1000
    assert offset > 5  # the scene is off its mean, so the two stand-ins can be told apart

    sighted = failures.episode(Goto(centre, top), suite, task, 0, seed, limit=80)
    blind = failures.episode(Goto(mean, top), suite, task, 0, seed, limit=80)
    assert abs(sighted["offset_mm"] - offset) < 1e-6 and abs(blind["offset_mm"] - offset) < 1e-6
    assert sighted["descent_mm"] < 2.5 and abs(sighted["descent_to_mean_mm"] - offset) < 2.5
    assert blind["descent_to_mean_mm"] < 2.5 and abs(blind["descent_mm"] - offset) < 2.5
    astray = failures.episode(Goto(mean + (mean - centre), top), suite, task, 0, seed, limit=80)
    assert abs(astray["descent_mm"] - 2 * offset) < 2.5
    row = failures.summary([sighted, astray], [suite]).splitlines()[2]
    assert "| 1 of 2 | 0.00 [" in row  # only the one aiming past the mean is farther off than blind; slopes 1 and -1 pool to 0
    est, lo, hi = failures.follow_slope_ci([sighted, blind, astray])
    assert lo <= est <= hi and lo < 0 < hi  # resampling three such different episodes leaves the sign open
    assert abs(failures.follow_slope([sighted]) - 1) < 0.1 and abs(failures.follow_slope([blind])) < 0.1
    assert abs(failures.follow_slope([astray]) + 1) < 0.1  # it goes the other way from the object

    path = tmp_path / "failures.json"
    path.write_text(json.dumps({"episodes_from": "unseen", "episodes": [sighted, blind, astray]}))
    failures.plot_descent([str(path)], str(tmp_path / "descent.png"))
    md = failures.report({"run": "r", "episodes": [sighted, blind, astray]}, "TABLE")
    assert "trials 0..0 of every task" in md and md.endswith("TABLE\n")
    assert (tmp_path / "descent.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_episodes_run_under_the_grasp_rule_given(monkeypatch):
    import predroute.data.tabletop as tabletop

    rules = []

    class Recording(TabletopEnv):
        def __init__(self, *args, grasp="strict", **kwargs):
            rules.append(grasp)
            super().__init__(*args, grasp=grasp, **kwargs)

    monkeypatch.setattr(tabletop, "TabletopEnv", Recording)
    env = TabletopEnv("object", 0, 16)
    env.reset(3)
    k = env.scene.goals[0].obj
    top = env.world.base[k][2] + env.world.bodies[k].height
    stand_in = Goto(env.world.centers()[k][:2], top)
    failures.episode(stand_in, "object", 0, 0, 3, limit=5, grasp="centring")
    failures.episode(stand_in, "object", 0, 0, 3, limit=5)
    assert rules == ["centring", "strict"]
