"""`predroute eval compare`: two policies' closed-loop evaluations compared episode by episode."""

from __future__ import annotations

import json

import pytest

from predroute.errors import UserError
from predroute.eval.compare import compare
from predroute.eval.evaluate import evaluate, make_config
from predroute.eval.records import cell_path


def write_eval(folder, outcomes, seed_of=lambda suite, task, trial: 1000 * task + trial, backend="tabletop"):
    """An evaluation folder with one record per {(suite, task, condition, trial): success}."""
    for (suite, task, condition, trial), success in outcomes.items():
        path = cell_path(folder, suite, condition)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a") as f:
            f.write(json.dumps({"suite": suite, "task": task, "condition": condition, "trial": trial,
                                "seed": seed_of(suite, task, trial), "success": success, "steps": 10,
                                "first_success": 10 if success else -1, "instruction": "x"}) + "\n")
    (folder / "config.json").write_text(json.dumps({"backend": backend, "seed": 0}))
    return folder


def keys(suites=("object", "goal"), conditions=("none", "position"), tasks=5, trials=2):
    return [(s, t, c, k) for s in suites for c in conditions for t in range(tasks) for k in range(trials)]


def row(result, name, condition, suite):
    (hit,) = [r for r in result["comparisons"][name] if r["condition"] == condition and r["suite"] == suite]
    return hit


def test_discordant_episodes_and_sign_test_are_counted_per_condition_and_suite(tmp_path):
    ks = keys()
    ref = {k: k[1] % 2 == 0 for k in ks}  # tasks 0, 2, 4 succeed
    # the other policy: also task 1 under position on the object suite (2 won), fails task 0 on goal (4 lost)
    other = {k: v or (k[0] == "object" and k[2] == "position" and k[1] == 1) for k, v in ref.items()}
    other.update({k: False for k in ks if k[0] == "goal" and k[1] == 0})
    res = compare([write_eval(tmp_path / "a", ref), write_eval(tmp_path / "b", other)], n_boot=200)
    r = row(res, "b", "position", "object")
    assert (r["n"], r["won"], r["lost"], r["reference"], r["other"]) == (10, 2, 0, 60.0, 80.0)
    assert r["p"] == pytest.approx(0.5)  # two discordant episodes, both won: 2 * 0.5**2
    r = row(res, "b", "position", "all")
    assert (r["n"], r["won"], r["lost"]) == (20, 2, 2) and r["difference"] == pytest.approx(0.0) and r["p"] == 1.0
    r = row(res, "b", "none", "goal")
    assert (r["won"], r["lost"], r["difference"]) == (0, 2, -20.0)
    assert [x["suite"] for x in res["comparisons"]["b"] if x["condition"] == "none"] == ["all", "object", "goal"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]  # nothing is written without --out


def test_the_interval_is_paired(tmp_path):
    """Identical outcomes give a difference of exactly 0 in every resample; an unpaired bootstrap of two
    success rates near 50% would not."""
    ks = keys()
    outcomes = {k: (k[1] + k[3]) % 2 == 0 for k in ks}
    res = compare([write_eval(tmp_path / "a", outcomes), write_eval(tmp_path / "b", outcomes)], n_boot=500,
                  out=tmp_path / "out")
    for r in res["comparisons"]["b"]:
        assert (r["low"], r["difference"], r["high"], r["won"], r["lost"], r["p"]) == (0.0, 0.0, 0.0, 0, 0, 1.0)
    assert "| none | all | 20 | 50.0 | 50.0 | +0.0 [+0.0, +0.0] | 0 | 0 | 1 |" in (tmp_path / "out" / "compare.md").read_text()
    assert json.loads((tmp_path / "out" / "compare.json").read_text())["reference"] == "a"


def test_only_shared_episodes_are_compared(tmp_path):
    ks = keys(conditions=("none",))
    partial = {k: True for k in ks if k[3] == 0}  # a killed evaluation: trial 1 not run
    res = compare([write_eval(tmp_path / "a", {k: False for k in ks}), write_eval(tmp_path / "b", partial)], n_boot=100)
    assert row(res, "b", "none", "all")["n"] == len(partial) and res["left_out"]["b"] == len(ks) - len(partial)
    assert row(res, "b", "none", "all")["won"] == len(partial)


def test_unpaired_evaluations_are_refused(tmp_path):
    ks = keys(conditions=("none",))
    a = write_eval(tmp_path / "a", {k: True for k in ks})
    shifted = write_eval(tmp_path / "b", {k: True for k in ks}, seed_of=lambda s, t, k: 7 + t + k)
    with pytest.raises(UserError, match=r"episode \('goal', 0, 'none', 0\).*same --seed"):
        compare([a, shifted])
    other_backend = write_eval(tmp_path / "c", {k: True for k in ks}, backend="tabletop-centring")
    with pytest.raises(UserError, match=r"c/config.json: backend is 'tabletop-centring'"):
        compare([a, other_backend])
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match=r"empty: no episode records"):
        compare([a, tmp_path / "empty"])
    with pytest.raises(UserError, match="at least two"):
        compare([a])
    with pytest.raises(UserError, match="--names"):
        compare([a, a], names=["x", "x"])


def test_expert_against_random_on_the_same_episodes(tmp_path):
    """Through the evaluator: the scripted expert wins every episode the uniform-random policy loses."""
    def run(policy):
        cfg = make_config(run=None, policy=policy, suites=("object",), conditions=("none",), trials=1, seed=0,
                          replan=None, backend="tabletop", batch=0, videos=0)
        evaluate(cfg, tmp_path / policy)
        return tmp_path / policy

    res = compare([run("random"), run("expert")], n_boot=200)
    r = row(res, "expert", "none", "all")
    assert r["n"] == 10 and r["lost"] == 0 and r["won"] >= 9 and r["p"] < 0.01 and r["low"] > 50.0


def test_the_figure_draws_the_pooled_rows_in_table_1_order(tmp_path):
    """compare.png is written beside compare.md; it draws, per condition, each policy's row over all suites
    (never a per-suite row), conditions in Table 1's order whatever order the records come in."""
    from predroute.eval.compare import pooled_rows

    ks = keys(conditions=("task", "none", "position"))
    ref = {k: k[1] % 2 == 0 for k in ks}
    better = {k: True for k in ks}
    res = compare([write_eval(tmp_path / "a", ref), write_eval(tmp_path / "b", better),
                   write_eval(tmp_path / "c", ref)], n_boot=200, out=tmp_path / "out")
    panels = pooled_rows(res["comparisons"])
    assert list(panels) == ["none", "position", "task"]
    for rows in panels.values():
        assert [name for name, _ in rows] == ["b", "c"]
        assert all(r["suite"] == "all" and r["n"] == 20 for _, r in rows)
        assert rows[0][1]["difference"] == pytest.approx(40.0) and rows[1][1]["difference"] == 0.0
    png = (tmp_path / "out" / "compare.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
