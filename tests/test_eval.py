"""The closed-loop evaluator (issue 14): ceiling and floor, resume, pairing, batched = one-at-a-time,
Table 1 = aggregate_suites."""

from __future__ import annotations

import json
import re
from dataclasses import asdict, replace

import numpy as np
import pytest

from predroute.errors import UserError
from predroute.eval import baselines, records
from predroute.eval.evaluate import evaluate, make_config
from predroute.eval.protocol import BatchEnv, Policy, episode_seed
from predroute.eval.runner import rollout
from predroute.eval.tabletop import BACKEND, CONDITIONS, ExpertPolicy, TabletopBatchEnv
from predroute.stats import aggregate_suites

SUITES = ("object", "spatial", "goal", "long")


def config(policy="expert", suites=SUITES, conditions=CONDITIONS, trials=1, **kw):
    args = dict(run=None, policy=policy, suites=suites, conditions=conditions, trials=trials, seed=0, replan=None,
                backend="tabletop", batch=0, videos=0)
    args.update(kw)
    return make_config(**args)


class ChunkedExpert:
    """A fixed policy with mixed outcomes: the expert's action repeated over a chunk of `horizon`, of
    which the evaluator executes `replan`; in about a third of the episodes, chosen from the seed, the
    first image and the instruction (so conditions differ), the gripper is held open and they fail.
    Logs every observation it is given, per (seed, t)."""

    name, wrist = "chunked-expert", False

    def __init__(self, env, horizon=3, replan=2, image_size=32):
        self.env, self.horizon, self.replan, self.image_size = env, horizon, replan, image_size
        self.seen = {}

    def reset(self, seeds):
        self.inner = ExpertPolicy(self.env)
        self.inner.reset(seeds)
        self.fail = {}

    def act(self, obs):
        for s, t, img, st, text in zip(obs["seed"], obs["t"], obs["agentview"], obs["state"], obs["instruction"],
                                       strict=True):
            self.seen[(int(s), int(t))] = (img.tobytes(), st.tobytes(), text)
            if t == 0:
                self.fail[int(s)] = (int(s) + int(img.mean() * 10) + len(text)) % 3 == 0
        a = self.inner.act(obs)
        a[[self.fail[int(s)] for s in obs["seed"]], :, 6] = -1.0
        return np.repeat(a, self.horizon, axis=1)


def chunked(backend, env):
    """`make_policy` of the evaluations that run the ChunkedExpert."""
    return ChunkedExpert(env)


def chunked_config(**kw):
    return replace(config("expert", **kw), policy="chunked-expert", image_size=32)


def test_protocols_are_implemented():
    env = BACKEND.make("object", "none", 32, False)
    assert isinstance(env, BatchEnv)
    assert isinstance(ExpertPolicy(env), Policy) and isinstance(baselines.RandomPolicy(), Policy)


def test_expert_succeeds_everywhere_random_almost_nowhere(tmp_path):
    expert = evaluate(config("expert"), tmp_path / "expert")
    random = evaluate(config("random"), tmp_path / "random")
    assert expert["episodes"] == random["episodes"] == 4 * 6 * 10
    for suite in SUITES:
        assert set(expert["success"][suite]) == set(CONDITIONS)
        for cond, pct in expert["success"][suite].items():
            assert pct >= 90.0, (suite, cond, pct)  # ten episodes a cell: at most one miss
    rand = [r["success"] for r in records.read_all(tmp_path / "random")]
    assert len(rand) == 240 and np.mean(rand) <= 0.02
    assert expert["table_1"]["retention"]["estimate"] > 0.9
    assert random["table_1"]["retention"] is None or random["table_1"]["retention"]["estimate"] is None


def test_records_are_complete_and_limits_stated(tmp_path):
    res = evaluate(config("random", suites=("object",), conditions=("none", "blur:2")), tmp_path)
    recs = records.read_all(tmp_path)
    assert {r["condition"] for r in recs} == {"none", "blur:2"}
    assert all(r["steps"] == res["config"]["limits"]["object"] and r["first_success"] == -1 for r in recs)
    assert {(r["task"], r["trial"]) for r in recs} == {(t, 0) for t in range(10)}
    limit = res["config"]["limits"]["object"]
    assert limit == BACKEND.max_steps("object") and f"object {limit}" in (tmp_path / "table_d1.md").read_text()
    assert "Table 1 needs" in (tmp_path / "table_1.md").read_text()  # not the paper's six conditions


def test_resume_equals_uninterrupted(tmp_path, monkeypatch):
    cfg = chunked_config(suites=("object", "spatial"), batch=5)
    full = evaluate(cfg, tmp_path / "full", make_policy=chunked)
    writes = {"n": 0}
    original = records.RecordWriter.write

    def dying(self, recs):
        original(self, recs)
        writes["n"] += 1
        if writes["n"] == 7:
            raise KeyboardInterrupt  # killed mid-cell
    monkeypatch.setattr(records.RecordWriter, "write", dying)
    with pytest.raises(KeyboardInterrupt):
        evaluate(cfg, tmp_path / "part", make_policy=chunked)
    monkeypatch.setattr(records.RecordWriter, "write", original)
    done = records.read_all(tmp_path / "part")
    assert 0 < len(done) < full["episodes"]
    cut = records.cell_path(tmp_path / "part", "object", "none")
    with open(cut, "a") as f:
        f.write('{"suite": "object", "task": 9, "condi')  # a line cut off by the kill
    ran = []
    real = rollout

    def counting(env, policy, tasks, *args, **kw):
        ran.extend(tasks)
        return real(env, policy, tasks, *args, **kw)
    import predroute.eval.runner as runner
    monkeypatch.setattr(runner, "rollout", counting)
    resumed = evaluate(cfg, tmp_path / "part", make_policy=chunked)
    assert len(ran) == full["episodes"] - len(done)  # nothing finished is rerun
    key = records.episode_key
    a = sorted(records.read_all(tmp_path / "full"), key=key)
    b = sorted(records.read_all(tmp_path / "part"), key=key)
    assert a == b
    assert 0 < np.mean([r["success"] for r in a]) < 1  # mixed outcomes, so the tables say something
    for name in ("table_1.md", "table_d1.md"):
        assert (tmp_path / "full" / name).read_text() == (tmp_path / "part" / name).read_text()
    assert full["table_1"] == resumed["table_1"]
    # results.json's timing sums every finished invocation, not only the last (a killed one is not timed)
    assert resumed["timing"]["invocations"] == 1 and resumed["timing"]["episodes_run"] == full["episodes"] - len(done)
    again = evaluate(cfg, tmp_path / "part", make_policy=chunked)  # nothing left: the totals stay
    assert again["timing"]["invocations"] == 1 and again["timing"]["env_steps"] == resumed["timing"]["env_steps"]
    assert again["timing"]["this_invocation"]["cells_run"] == 0


def test_resume_refuses_another_policy(tmp_path):
    evaluate(config("random", suites=("object",), conditions=("none",)), tmp_path)
    with pytest.raises(UserError, match="policy"):
        evaluate(config("expert", suites=("object",), conditions=("none",)), tmp_path)


def test_resume_reads_an_old_config_without_precision_as_fp32(tmp_path):
    evaluate(config("random", suites=("object",), conditions=("none",)), tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    del saved["precision"]  # written before the field existed
    (tmp_path / "config.json").write_text(json.dumps(saved))
    again = evaluate(config("random", suites=("object",), conditions=("none",)), tmp_path)
    assert again["timing"]["this_invocation"]["cells_run"] == 0
    saved["precision"] = "bf16"  # another precision's records must not be mixed in
    (tmp_path / "config.json").write_text(json.dumps(saved))
    with pytest.raises(UserError, match="precision"):
        evaluate(config("random", suites=("object",), conditions=("none",)), tmp_path)


def _scene(condition, task, seed, suite="spatial"):
    env = TabletopBatchEnv(suite, condition, 32)
    env.reset([task], [0], [seed])
    return env.privileged()[0].scene, env.observe()


@pytest.mark.parametrize("suite", ["object", "spatial", "goal", "long"])
def test_pairing_same_scene_with_only_the_named_change(suite):
    seed = episode_seed(0, suite, 3, 4)
    assert seed == episode_seed(0, suite, 3, 4) != episode_seed(0, suite, 3, 5)
    base, obs = _scene("none", 3, seed, suite)
    again, obs2 = _scene("none", 3, seed, suite)
    other, _ = _scene("none", 3, episode_seed(0, suite, 3, 5), suite)
    assert np.array_equal(base.xy, again.xy) and np.array_equal(obs["agentview"], obs2["agentview"])
    assert not np.array_equal(base.xy, other.xy)
    k = len(base.bodies)

    def same(s, *fields):
        for f in fields:
            a, b = getattr(s, f), getattr(base, f)
            if f in ("xy", "eef0"):
                assert np.array_equal(a[:k] if f == "xy" else a, b), f
            elif f in ("bodies", "names"):
                assert list(a)[:k] == list(b), f
            else:
                assert a == b, f
    everything = ("xy", "eef0", "bodies", "names", "instruction", "goals", "style", "blur")
    changed = {"language": ("instruction",), "position": ("xy",), "object": ("bodies",),
               "task": ("instruction", "goals"), "environment": ("style",), "blur:2": ("blur",)}
    for cond, named in changed.items():
        scene, _ = _scene(cond, 3, seed, suite)
        same(scene, *[f for f in everything if f not in named])
        assert any(getattr(scene, f) != getattr(base, f) if f not in ("xy",) else not np.array_equal(
            scene.xy, base.xy) for f in named), cond


def test_batched_equals_one_at_a_time():
    tasks = [t for t in range(10) for _ in range(2)]
    trials = [k for _ in range(10) for k in range(2)]
    seeds = [episode_seed(1, "goal", t, k) for t, k in zip(tasks, trials, strict=True)]
    env = TabletopBatchEnv("goal", "position", 32)
    batched = ChunkedExpert(env)
    rec_b, _ = rollout(env, batched, tasks, trials, seeds, replan=2)
    rec_1, seen_1 = [], {}
    for t, k, s in zip(tasks, trials, seeds, strict=True):
        one_env = TabletopBatchEnv("goal", "position", 32)
        one = ChunkedExpert(one_env)
        rec_1 += rollout(one_env, one, [t], [k], [s], replan=2)[0]
        seen_1.update(one.seen)
    key = records.episode_key
    assert sorted(rec_b, key=key) == sorted(rec_1, key=key)
    assert batched.seen == seen_1  # every observation identical, episode by episode and step by step
    outcomes = [r["success"] for r in rec_b]
    assert 0 < np.mean(outcomes) < 1
    assert len({r["steps"] for r in rec_b}) > 3  # episodes finish at different steps: masking is exercised


def test_replan_executes_the_first_replan_actions_of_each_chunk():
    env = TabletopBatchEnv("object", "none", 32)
    calls = []

    class Sway:  # x actions 0.5, -0.25, 0.25, 0.5 | 1, 1: executing the first four moves x by 1.0 * MAX_DELTA
        name, image_size, wrist, replan, uses_images = "sway", None, False, 4, False

        def reset(self, seeds):
            pass

        def act(self, obs):
            calls.append((obs["t"].copy(), obs["state"][:, 0].copy()))
            chunk = np.zeros((len(obs["t"]), 6, 7), np.float32)
            chunk[:, :, 0] = [0.5, -0.25, 0.25, 0.5, 1.0, 1.0]
            return chunk
    rollout(env, Sway(), [0, 1], [0, 0], [1, 2], replan=4)
    assert len(calls) == int(np.ceil(env.max_steps / 4))
    assert all((t == 4 * i).all() for i, (t, _) in enumerate(calls))
    for (_, x0), (_, x1) in zip(calls[:3], calls[1:4], strict=True):
        assert np.allclose(x1 - x0, 0.05, atol=1e-6)  # MAX_DELTA * (0.5 - 0.25 + 0.25 + 0.5)


def test_table_1_equals_aggregate_suites(tmp_path):
    res = evaluate(chunked_config(suites=("object", "long")), tmp_path, make_policy=chunked)
    per_cell = {}
    for r in records.read_all(tmp_path):
        per_cell.setdefault(r["suite"], {}).setdefault(r["condition"], []).append(r["success"])
    per_suite = {s: {c: 100.0 * np.mean(v) for c, v in conds.items()} for s, conds in per_cell.items()}
    want = aggregate_suites(per_suite)
    row = (tmp_path / "table_1.md").read_text().splitlines()[4]
    numbers = [float(m) for m in re.findall(r"\| [^|]*?(-?\d+\.\d+) \[", row)]
    header = (tmp_path / "table_1.md").read_text().splitlines()[2]
    assert "PRO mean" in header and "Ret." in header
    expect = [want[c] for c in CONDITIONS] + [want["pro_mean"], want["retention"]]
    assert np.allclose(numbers[:-1], np.round(expect[:-1], 1), atol=0.051)
    assert abs(numbers[-1] - want["retention"]) <= 0.00051  # three decimals (2.0625 prints 2.062)
    assert np.isfinite(want["retention"]) and want["pro_mean"] > 0
    for column in ("none", "pro_mean"):  # always defined: the interval brackets the estimate
        iv = res["table_1"][column]
        assert iv["low"] <= want[column] <= iv["high"]
    iv = res["table_1"]["retention"]  # undefined (None) when some resample leaves a suite at 0 unperturbed
    assert iv["low"] is None or iv["low"] <= want["retention"] <= iv["high"]


def test_jobs_spread_cells_same_records(tmp_path):
    cfg = config("expert", suites=("object",), conditions=("none", "task"))
    evaluate(cfg, tmp_path / "one", jobs=1)
    evaluate(cfg, tmp_path / "two", jobs=2)
    key = records.episode_key
    assert sorted(records.read_all(tmp_path / "one"), key=key) == sorted(records.read_all(tmp_path / "two"), key=key)


def test_slurm_launcher_runs_the_cells_as_jobs(tmp_path):
    from predroute.train.launch import SlurmOptions

    cfg = config("expert", suites=("goal",), conditions=("none", "language"))
    res = evaluate(cfg, tmp_path / "slurm", slurm=SlurmOptions(cluster="debug"))
    local = evaluate(cfg, tmp_path / "local")
    assert res["success"] == local["success"] and res["episodes"] == 20
    key = records.episode_key
    assert sorted(records.read_all(tmp_path / "slurm"), key=key) == sorted(records.read_all(tmp_path / "local"), key=key)


def test_videos_and_outputs(tmp_path):
    evaluate(config("expert", suites=("spatial",), conditions=("none", "environment"), videos=1), tmp_path)
    gifs = sorted(p.name for p in (tmp_path / "rollouts").glob("*.gif"))
    assert gifs == ["spatial__environment__task0_trial0.gif", "spatial__none__task0_trial0.gif"]
    from PIL import Image
    with Image.open(tmp_path / "rollouts" / gifs[0]) as im:
        assert im.n_frames > 10
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["config"] == json.loads(json.dumps(asdict(config("expert", suites=("spatial",),
                                                                conditions=("none", "environment"), videos=1))))
    assert (tmp_path / "summary.png").stat().st_size > 1000


@pytest.mark.parametrize("kw, match", [
    (dict(conditions=("position", "wobble")), "wobble"),
    (dict(suites=("kitchen",)), "kitchen"),
    (dict(policy="greedy"), "--policy"),
    (dict(trials=0), "--trials"),
    (dict(replan=0), "--replan"),
    (dict(backend="mujoco"), "--backend"),
    (dict(precision="fp16"), "--precision"),
    (dict(policy="expert", precision="bf16"), "scripted"),
])
def test_bad_input_is_one_line_user_error(kw, match):
    with pytest.raises(UserError, match=match):
        config(**kw)


def test_cells_run_longest_first_so_a_pool_does_not_end_on_one_long_cell():
    from predroute.eval.evaluate import longest_first

    todo = {("object", "none"): [0] * 40, ("long", "none"): [0] * 40, ("long", "task"): [0] * 3,
            ("spatial", "none"): [0] * 40, ("goal", "none"): [0] * 40}
    limits = {"object": 470, "spatial": 430, "goal": 440, "long": 650}
    order = longest_first(todo, limits)
    assert list(order) == [("long", "none"), ("object", "none"), ("goal", "none"), ("spatial", "none"),
                           ("long", "task")]  # 3 episodes left of a long cell: last, since a resume left little
    assert order == todo  # the same cells and episodes
    assert list(longest_first({("a", "x"): [0], ("a", "y"): [0]}, {"a": 1})) == [("a", "x"), ("a", "y")]  # ties


def test_int8_is_refused_off_the_cpu(tmp_path):
    with pytest.raises(UserError, match="--precision int8: runs on the CPU"):
        config(None, run=str(tmp_path), precision="int8", device="cuda")
    with pytest.raises(UserError, match="scripted"):
        config("expert", precision="int8")


def test_truncated_last_line_tolerated_but_not_a_middle_one(tmp_path):
    path = tmp_path / "records" / "object__none.jsonl"
    path.parent.mkdir()
    good = {f: 0 for f in records.FIELDS} | {"suite": "object", "condition": "none", "instruction": "x"}
    path.write_text(json.dumps(good) + "\n" + json.dumps(good)[:20])
    assert len(records.read_records(path, repair=True)) == 1
    assert path.read_text() == json.dumps(good) + "\n"
    path.write_text(json.dumps(good)[:20] + "\n" + json.dumps(good) + "\n")
    with pytest.raises(UserError, match="line 1"):
        records.read_records(path)


def test_tables_over_training_seeds(tmp_path):
    from predroute.eval.evaluate import seed_runs, write_seed_outputs
    from predroute.stats import seed_summary

    cfg = chunked_config(suites=("spatial",))
    a = evaluate(cfg, tmp_path / "seed_0", make_policy=chunked)
    b = evaluate(config("expert", suites=("spatial",)), tmp_path / "seed_1")
    out = write_seed_outputs("variant", [a, b], tmp_path)
    mean, std = seed_summary([a["table_1"]["none"]["estimate"], b["table_1"]["none"]["estimate"]])
    assert out["table_1"]["none"]["mean"] == pytest.approx(mean)
    assert out["table_1"]["none"]["std"] == pytest.approx(std)
    row = (tmp_path / "table_1.md").read_text().splitlines()[4]
    assert row.startswith(f"| variant | {mean:.1f} ± {std:.1f} |")
    lang = np.mean([a["success"]["spatial"]["language"], b["success"]["spatial"]["language"]])
    assert f"| Spatial | {np.mean([a['success']['spatial']['none'], 100.0]):.1f} | {lang:.1f} |" in \
        (tmp_path / "table_d1.md").read_text()
    (tmp_path / "multi" / "seed_2").mkdir(parents=True)
    (tmp_path / "multi" / "seed_2" / "config.json").write_text("{}")
    (tmp_path / "multi" / "seed_10").mkdir()
    (tmp_path / "multi" / "seed_10" / "config.json").write_text("{}")
    assert [d.name for d in seed_runs(str(tmp_path / "multi"))] == ["seed_2", "seed_10"]
    assert seed_runs(str(tmp_path / "multi" / "seed_2")) is None


def test_suites_and_conditions_default_to_the_backends():
    from predroute.eval.evaluate import make_config
    from predroute.eval.tabletop import CONDITIONS

    cfg = make_config(None, "random", None, None, 1, 0, None, "tabletop", 0, 0)
    assert cfg.suites == ("object", "spatial", "goal", "long") and cfg.conditions == CONDITIONS
    assert make_config(None, "random", ("goal",), ("position",), 1, 0, None, "tabletop", 0, 0).conditions == ("position",)


def test_table_1_over_the_families_a_backend_has():
    """Real LIBERO-PRO ships no environment family: Table 1 then averages the four it has, equal to
    aggregate_suites over those four, and its note says that it is not the paper's five-family mean."""
    from predroute.eval import tables

    fams = ("language", "position", "object", "task")
    rng = np.random.default_rng(0)
    recs = [{"suite": s, "task": t, "trial": k, "condition": c, "success": bool(rng.random() < p)}
            for s in ("libero_object", "libero_goal") for t in range(3) for k in range(4)
            for c, p in zip(("none", *fams), (0.9, 0.7, 0.4, 0.6, 0.5), strict=True)]
    assert tables.table1_columns(recs) is None  # the five families are not all there
    cols = tables.table1_columns(recs, n_boot=200, families=fams)
    want = aggregate_suites(tables.cell_success(recs), families=fams)
    assert set(cols) == {"none", *fams, "pro_mean", "retention"}
    for k, v in want.items():
        assert cols[k].estimate == pytest.approx(v)
    assert want["pro_mean"] == pytest.approx(np.mean([want[c] for c in fams]))
    text = tables.table_1("expert", cols, "note", fams)
    assert "environment, which this backend does not offer" in text and "Env." not in text
    with pytest.raises(UserError, match="families"):
        aggregate_suites(tables.cell_success(recs), families=("weather",))


@pytest.mark.parametrize("caps, slow", [({"avx2": True}, True), ({"avx2": True, "avx512_bf16": True}, False),
                                        ({"amx_bf16": True}, False)])
def test_bf16_on_a_cpu_without_bf16_matrix_units_warns(tmp_path, monkeypatch, caps, slow):
    import warnings

    import torch

    from predroute.policies.config import bf16_unsupported

    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: {"cpu_name": "Test CPU", **caps})
    monkeypatch.setattr(baselines, "policy_needs", lambda *a, **k: (64, False))  # no trained run needed
    (tmp_path / "config.json").write_text(json.dumps({"grasp": "strict"}))
    assert (bf16_unsupported("cpu") is not None) == slow
    assert bf16_unsupported("cuda") is None  # only a CPU emulates bf16
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        config(None, run=str(tmp_path), precision="bf16")
        config(None, run=str(tmp_path), precision="fp32")
    said = [str(w.message) for w in seen if "bf16" in str(w.message)]
    assert len(said) == int(slow)
    if slow:
        assert "Test CPU" in said[0] and "--precision fp32" in said[0]


def test_bf16_matmul_benchmark_prints_both_dtypes_side_by_side():
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).parents[1]
    env = {**os.environ, "PYTHONPATH": str(root / "src")}
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "bf16_matmul.py"), "--sizes", "32", "64",
                          "--repeats", "2"], capture_output=True, text=True, env=env, check=True).stdout
    rows = [line.split("|")[1:-1] for line in out.splitlines() if re.match(r"\| \d+ \|", line)]
    assert [int(r[0]) for r in rows] == [32, 64]
    for _, f32, b16, ratio in rows:
        assert float(f32) > 0 and float(b16) > 0
        assert abs(float(ratio) - float(b16) / float(f32)) < 0.01 + 0.05 * float(ratio)
    assert "--precision bf16 here:" in out
