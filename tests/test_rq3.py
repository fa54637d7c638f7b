"""The RQ3 study (issue 15, item 1): end to end at the smoke preset, reuse on a rerun, Table 1 =
aggregate_suites over seeds, Figure D.2's offsets."""

from __future__ import annotations

import json

import numpy as np
import pytest

from predroute.errors import UserError
from predroute.eval import protocol
from predroute.eval.tabletop import CONDITIONS, TabletopBackend, TabletopBatchEnv
from predroute.stats import aggregate_suites, seed_summary
from predroute.studies import rq3
from predroute.train.presets import POLICY_PRESETS

LIMIT = 3  # steps per episode of the quick backend


class QuickEnv(TabletopBatchEnv):
    """Tabletop episodes of LIMIT steps that succeed when the policy's first x action exceeds a threshold
    of the condition: outcomes follow the trained policy (they differ across variants and seeds) and
    the condition (retention is not 1) at a few steps each."""

    def _advance(self, episode, action):
        _, truncated = super()._advance(episode, action)
        threshold = -0.4 + 0.15 * CONDITIONS.index(self.condition)
        return episode.t == 1 and float(action[0]) > threshold, truncated


class QuickBackend(TabletopBackend):
    name = "quick"

    def n_tasks(self, suite: str) -> int:
        return min(3, super().n_tasks(suite))

    def max_steps(self, suite: str) -> int:
        return LIMIT

    def make(self, suite, condition, size, wrist):
        self._check(suite)
        return QuickEnv(suite, condition, size, wrist, max_steps=LIMIT)


QUICK = QuickBackend()
VARIANTS = ("none", "anchored_full", "vision")
SEEDS = (0, 1)
SUITES = ("object", "spatial")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("PREDROUTE_CACHE", str(tmp_path_factory.mktemp("cache")))
    mp.setitem(protocol.BACKENDS, "quick", f"{__name__}:QUICK")
    out = tmp_path_factory.mktemp("rq3")
    kw = dict(preset="smoke", seeds=SEEDS, variants=VARIANTS, out=str(out), jobs=1, trials=2, suites=SUITES,
              backend="quick")
    first = rq3.main(**kw)
    yield out, kw, first
    mp.undo()


def test_smoke_study_writes_every_table_and_figure(study):
    out, _, res = study
    for name in ("table_1.md", "table_d1.md", "results.json", "summary.png", "anchored_index.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert sorted(res["study"]["trained_now"]) == sorted(rq3.run_name(v, s) for v in VARIANTS for s in SEEDS)
    for v in VARIANTS:
        for s in SEEDS:
            name = rq3.run_name(v, s)
            assert (out / "runs" / name / "final" / "model.safetensors").is_file()
            assert (out / "logs" / f"{name}.log").read_text().strip()  # training and evaluation output
            run = res["runs"][name]
            assert run["episodes"] == len(SUITES) * 6 * 3 * 2  # suites x conditions x tasks x trials
            assert res["train_config"][name]["model"]["interface"] == v and res["train_config"][name]["seed"] == s
    saved = json.loads((out / "results.json").read_text())
    assert saved["study"]["commit"] and saved["eval_config"][rq3.run_name("vision", 0)]["backend"] == "quick"
    t1 = (out / "table_1.md").read_text()
    for v in VARIANTS:
        assert rq3.LABELS[v] in t1 and " | ".join(rq3.PAPER_T1[v]) in t1
    d1 = (out / "table_d1.md").read_text()
    assert d1.count("| Object |") == len(VARIANTS) and d1.count("| Spatial |") == len(VARIANTS)


def test_diagnostics_write_tables_d3_d4_and_the_association(study):
    out, _, res = study
    diag = res["diagnostics"]
    assert sorted(res["study"]["audited_now"]) == sorted(res["runs"])
    for v in VARIANTS:
        for s in SEEDS:
            record = diag["records"][rq3.run_name(v, s)]
            assert ("credit" in record) == (v != "none")  # the baseline has no forecast loss to attribute
            assert set(record["probes"]) == {"0", "2"}  # the prefix input and every other layer (depth 2)
            assert json.loads((out / "diagnostics" / f"{rq3.run_name(v, s)}.json").read_text())["probes"] == \
                record["probes"]
    shares = [diag["records"][rq3.run_name("vision", s)]["credit"]["0"]["same_region_share"] for s in SEEDS]
    mean, std = seed_summary(shares)
    row = next(line for line in (out / "table_d3.md").read_text().splitlines() if line.startswith("| Vision-token |"))
    assert row.split(" | ")[1] == f"{mean:.3f} ± {std:.3f}"
    assert "Baseline" not in (out / "table_d3.md").read_text()
    d4 = (out / "table_d4.md").read_text()
    assert all(rq3.LABELS[v] in d4 for v in VARIANTS) and "object_displacement" in d4
    assoc = diag["association"]
    assert assoc["layer"] == 2 and len(assoc["points"]) == len(VARIANTS) * len(SEEDS)
    position = {rq3.run_name(v, s): np.mean([c["position"] for c in res["runs"][rq3.run_name(v, s)]["success"].values()])
                for v in VARIANTS for s in SEEDS}
    assert {p["name"]: p["success"] for p in assoc["points"]} == pytest.approx(position)
    if "r" in assoc:  # defined unless every run has the same R^2 or the same success
        assert (out / "association.png").is_file() and -1 <= assoc["r"] <= 1
        x, y = zip(*[(p["r2"], p["success"]) for p in assoc["points"]], strict=True)
        assert assoc["r"] == pytest.approx(np.corrcoef(x, y)[0, 1])


def test_table_d5_sets_native_against_anchored_indices_layer_by_layer(study):
    from predroute.diagnostics.policy_audit import POLICY_PROBES
    from predroute.studies import rq3_audit

    out, _, res = study
    assert not (out / "table_d5.md").exists()  # the fixture has no native M = N variant to compare with
    planted = {"special_full": (0.1, 0.3), "anchored_full": (0.5, 0.9)}  # seed 0, seed 1 at layer l: value * l
    records = {(v, s): {"probes": {str(layer): {p: vals[s] * layer + (p == "object_position") for p in POLICY_PROBES}
                                   for layer in (0, 2, 4)}} for v, vals in planted.items() for s in (0, 1)}
    table = rq3_audit.table_d5(records, ("none", "special_full", "anchored_full"), (0, 1), depth=4)
    head, _, variable, anchored = table.split("\n\n")[1].splitlines()
    # the prefix input left out; position at the association layer (nearest 2/3 of the depth)
    assert head == "| Variant | Future disp. L2 | Future disp. L4 | Position L2 |"
    mean, std = seed_summary([0.5 * 4, 0.9 * 4])
    assert anchored.split(" | ")[2] == f"{mean:.3f} ± {std:.3f}"
    mean, std = seed_summary([0.1 * 2 + 1, 0.3 * 2 + 1])
    assert variable.startswith("| Variable index |") and variable.split(" | ")[3] == f"{mean:.3f} ± {std:.3f} |"
    assert rq3_audit.table_d5(records, ("special_full",), (0, 1), depth=4) is None


def test_status_reports_each_run_without_writing_anything(study, tmp_path, capsys):
    out, kw, res = study
    files = sorted((p, p.stat().st_mtime_ns) for p in out.rglob("*"))
    rows = rq3.main(**kw, status=True)["status"]
    assert sorted((p, p.stat().st_mtime_ns) for p in out.rglob("*")) == files
    assert set(rows) == set(res["runs"])
    episodes = {name: run["episodes"] for name, run in res["runs"].items()}
    for name, row in rows.items():
        assert row["training"] == "finished" and row["evaluated"] and row["diagnosed"]
        assert row["episodes_done"] == row["episodes"] == episodes[name]
    assert f"{len(rows)}/{len(rows)} trained, {len(rows)}/{len(rows)} evaluated" in capsys.readouterr().out
    fresh = rq3.main(**{**kw, "out": str(tmp_path / "fresh")}, status=True)["status"]
    assert all(r["training"] == "not started" and r["episodes"] is None for r in fresh.values())
    assert not (tmp_path / "fresh").exists()


def test_table_1_is_aggregate_suites_over_seeds(study):
    out, _, res = study
    for v in VARIANTS:
        per_seed = [res["runs"][rq3.run_name(v, s)]["success"] for s in SEEDS]
        assert all(cells["none"] > 0 for success in per_seed for cells in success.values()), "retention undefined"
        agg = [aggregate_suites(success) for success in per_seed]
        columns = res["table_1"][v]
        for column in ("none", "language", "position", "object", "task", "environment", "pro_mean", "retention"):
            mean, std = seed_summary([a[column] for a in agg])
            assert columns[column]["mean"] == pytest.approx(mean) and columns[column]["std"] == pytest.approx(std)
        row = next(line for line in (out / "table_1.md").read_text().splitlines()
                   if line.startswith(f"| {rq3.LABELS[v]} |") and "±" in line)
        mean, std = seed_summary([a["position"] for a in agg])
        assert f"| {mean:.1f} ± {std:.1f} |" in row
        d1 = np.mean([success["spatial"]["position"] for success in per_seed])
        block = (out / "table_d1.md").read_text().split(f"| *{rq3.LABELS[v]}* |")[1]
        spatial = next(line for line in block.splitlines() if line.startswith("| Spatial |"))
        assert spatial.split(" | ")[3] == f"{d1:.1f}"  # none, lang., pos.
    # the outcomes differ across runs and conditions (the quick backend's success follows each policy)
    assert len({json.dumps(res["runs"][rq3.run_name(v, s)]["success"]) for v in VARIANTS for s in SEEDS}) > 1
    assert len({round(res["table_1"][v][c]["mean"], 6) for v in VARIANTS for c in ("none", "position", "task")}) > 1


def test_finished_only_writes_tables_over_each_variants_finished_seeds(study, tmp_path):
    """Midway through a study: --finished-only trains and evaluates nothing and writes every table over
    the runs that are finished, each variant over its own seeds, and says so."""
    import shutil

    out, kw, first = study
    moved = tmp_path / "rq3"
    shutil.copytree(out, moved)
    whole = rq3.main(**{**kw, "out": str(moved)}, finished_only=True)  # every run finished: the whole study
    assert whole["study"]["seeds"] == first["study"]["seeds"] and whole["table_1"] == first["table_1"]
    for table in sorted(path.name for path in out.glob("table_*.md")):
        assert (moved / table).read_text() == (out / table).read_text(), table
    name = rq3.run_name("vision", 1)
    shutil.rmtree(moved / "runs" / name)
    shutil.rmtree(moved / "eval" / name)
    (moved / "diagnostics" / f"{name}.json").unlink()
    partial = rq3.main(**{**kw, "out": str(moved)}, finished_only=True)
    assert partial["study"]["trained_now"] == partial["study"]["evaluated_now"] == partial["study"]["audited_now"] == []
    assert not (moved / "runs" / name).exists() and not (moved / "eval" / name).exists()
    assert partial["study"]["seeds"] == {"none": [0, 1], "anchored_full": [0, 1], "vision": [0]}
    assert name not in partial["runs"] and len(partial["runs"]) == len(first["runs"]) - 1
    assert partial["table_1"]["none"] == first["table_1"]["none"]  # both seeds finished: the same cells
    alone = aggregate_suites(first["runs"][rq3.run_name("vision", 0)]["success"])
    assert partial["table_1"]["vision"]["position"]["mean"] == pytest.approx(alone["position"])
    assert partial["table_1"]["vision"] != first["table_1"]["vision"]
    for table in ("table_1.md", "table_d1.md", "table_d3.md", "table_d4.md"):
        assert "vision 0)" in (moved / table).read_text().replace("\n", " "), table
    assert "2 seed(s)" in (out / "table_d4.md").read_text()  # the whole study still says its seed count
    with pytest.raises(UserError, match="no finished run"):
        rq3.main(**{**kw, "out": str(tmp_path / "empty")}, finished_only=True)
    with pytest.raises(UserError, match="give one of them"):
        rq3.main(**kw, finished_only=True, status=True)


def test_rerun_reuses_every_run_and_evaluation(study):
    out, kw, _ = study
    stamps = {p: p.stat().st_mtime_ns for p in [*out.glob("runs/*/final/model.safetensors"),
                                                 *out.glob("eval/*/records/*.jsonl")]}
    again = rq3.main(**kw)
    assert again["study"]["trained_now"] == [] and again["study"]["evaluated_now"] == []
    assert again["study"]["audited_now"] == []
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert again["table_1"] == json.loads((out / "results.json").read_text())["table_1"]


def test_a_killed_evaluation_resumes_with_only_its_missing_episodes(study):
    out, kw, first = study
    name = rq3.run_name("vision", 1)
    cell = out / "eval" / name / "records" / "spatial__position.jsonl"
    lines = cell.read_text().splitlines(keepends=True)
    cell.write_text("".join(lines[:2]))  # the evaluation "killed" after two episodes of this cell
    (out / "eval" / name / "results.json").unlink()
    tables = {t: (out / t).read_text() for t in ("table_d3.md", "table_d4.md")}
    row = rq3.main(**kw, status=True)["status"][name]
    assert not row["evaluated"] and row["episodes"] - row["episodes_done"] == len(lines) - 2
    again = rq3.main(**{**kw, "diagnostics": False})
    assert again["study"]["evaluated_now"] == [name] and again["study"]["trained_now"] == []
    assert "diagnostics" not in again and again["study"]["audited_now"] == []
    assert not any((out / t).exists() for t in tables)  # no audit tables beside a results.json without them
    assert cell.read_text().splitlines(keepends=True)[:2] == lines[:2] and len(cell.read_text().splitlines()) == len(lines)
    assert again["runs"][name]["success"] == first["runs"][name]["success"]
    full = rq3.main(**kw)  # diagnostics on again: written from the per-run cache, nothing recomputed
    assert full["study"]["audited_now"] == [] and {t: (out / t).read_text() for t in tables} == tables


def test_bf16_evaluations_are_their_own_and_reuse_the_trained_runs(study, tmp_path):
    import shutil

    out, kw, first = study
    shutil.copytree(out / "runs", tmp_path / "runs")
    bf16 = rq3.main(**{**kw, "out": str(tmp_path), "variants": ("vision",), "seeds": (1,), "precision": "bf16",
                       "diagnostics": False})
    assert bf16["study"]["trained_now"] == [] and bf16["study"]["evaluated_now"] == [rq3.run_name("vision", 1)]
    assert bf16["study"]["precision"] == "bf16" and first["study"]["precision"] == "fp32"
    assert {c["precision"] for c in bf16["eval_config"].values()} == {"bf16"}
    assert {c["precision"] for c in first["eval_config"].values()} == {"fp32"}


def test_index_offsets_anchored_constant_native_follow_the_instruction(study):
    _, _, res = study
    cfg = POLICY_PRESETS["smoke"].model
    d = 2 * cfg.num_patches  # main + wrist camera tokens precede the language
    texts = ["pick up the bowl", "put the black bowl on the plate", "open the top drawer and put the bowl inside it"]
    off = rq3.index_offsets(cfg, texts)
    assert off["n_visual"] == d and off["anchored"] == [d] * len(texts)
    assert off["native"] == [d + n + 1 for n in off["n_lang"]]  # after the words and the state token
    assert len(set(off["n_lang"])) == len(texts)
    study_off = res["offsets"]  # the training instructions of the smoke study
    assert len(set(study_off["anchored"])) == 1 and len(set(study_off["native"])) > 1
    assert len(study_off["instructions"]) == len(set(study_off["instructions"])) > 1


def test_bad_arguments_are_one_line_user_errors(tmp_path):
    with pytest.raises(UserError, match="--variants"):
        rq3.main(preset="smoke", seeds=(0,), variants=("vision", "pixels"), out=str(tmp_path))
    with pytest.raises(UserError, match="repeated"):
        rq3.main(preset="smoke", seeds=(0,), variants=("vision", "vision"), out=str(tmp_path))
    with pytest.raises(UserError, match="--preset"):
        rq3.main(preset="huge", seeds=(0,), out=str(tmp_path))
    with pytest.raises(UserError, match="--jobs"):
        rq3.main(preset="smoke", seeds=(0,), jobs=0, out=str(tmp_path))


QUICK_CENTRING = QuickBackend(grasp="centring")
QUICK_CENTRING.name = "quick-centring"


def test_a_centring_study_trains_banks_and_evaluates_under_the_centring_rule(study, tmp_path, monkeypatch):
    """--grasp centring: the demonstrations, the probe bank's expert episodes and the evaluation all
    use the centring world."""
    import predroute.data.tabletop as tabletop

    _, kw, first = study
    monkeypatch.setitem(protocol.BACKENDS, "quick-centring", f"{__name__}:QUICK_CENTRING")
    rules, generate = [], tabletop.generate_episode
    monkeypatch.setattr(tabletop, "generate_episode", lambda *a, **k: rules.append(k.get("grasp")) or generate(*a, **k))
    res = rq3.main(**{**kw, "out": str(tmp_path), "variants": ("vision",), "seeds": (0,), "grasp": "centring",
                      "backend": "quick-centring"})
    name = rq3.run_name("vision", 0)
    assert res["study"]["grasp"] == "centring" and res["study"]["trained_now"] == [name]
    assert res["train_config"][name]["grasp"] == "centring" and first["train_config"][name]["grasp"] == "strict"
    assert res["eval_config"][name]["backend"] == "quick-centring"
    assert json.loads((tmp_path / "runs" / name / "config.json").read_text())["grasp"] == "centring"
    assert (tmp_path / "diagnostics" / "bank_centring.npz").is_file()
    assert not (tmp_path / "diagnostics" / "bank.npz").exists()
    assert rules and set(rules) == {"centring"}  # every bank episode drawn in the centring world


def test_another_grasp_rule_in_a_study_folder_is_refused_before_anything_trains(study, tmp_path, monkeypatch):
    """A strict study's folder rerun with --grasp centring names the differing field up front, instead
    of failing inside a worker after other runs started."""
    import shutil

    out, kw, _ = study
    shutil.copytree(out / "runs", tmp_path / "runs")
    monkeypatch.setitem(protocol.BACKENDS, "quick-centring", f"{__name__}:QUICK_CENTRING")
    with pytest.raises(UserError, match=r"none_seed0/config.json: .*another config \(fields grasp differ\)"):
        rq3.main(**{**kw, "out": str(tmp_path), "variants": ("none", "vision"), "seeds": (0,), "grasp": "centring",
                    "backend": "quick-centring"})
    assert not (tmp_path / "logs").exists() and not (tmp_path / "diagnostics").exists()


def test_a_backend_of_another_grasp_rule_is_refused_before_anything_trains(tmp_path):
    with pytest.raises(UserError, match="--backend tabletop: its grasp rule is 'strict'.*tabletop-centring"):
        rq3.main(preset="smoke", seeds=(0,), variants=("none",), grasp="centring", backend="tabletop",
                 out=str(tmp_path))
    assert not (tmp_path / "runs").exists()
    assert rq3.study_backend(None, "centring") == "tabletop-centring" and rq3.study_backend(None, "strict") == "tabletop"


def test_an_exported_study_copied_back_is_read_not_retrained(study, tmp_path):
    import shutil

    out, kw, _ = study
    dest = tmp_path / "export"
    dest.mkdir()
    (dest / "export.json").write_text("{}")
    (dest / "stale.txt").write_text("from an earlier export")  # an export folder is replaced whole
    names = sorted(rq3.run_name(v, s) for v in VARIANTS for s in SEEDS)
    assert sorted(rq3.main(**kw, export=str(dest))["exported"]) == names
    assert not (dest / "stale.txt").exists() and json.loads((dest / "export.json").read_text())["runs"]
    assert not list(dest.rglob("*.safetensors")) and not list(dest.rglob("checkpoints"))
    assert not list(dest.rglob("*.npz"))  # no probe bank: rebuilt (seeded) only if a run is diagnosed again
    assert list((out / "runs").rglob(".lock")) and not list(dest.rglob(".lock"))  # training locks stay behind
    for table in ("table_1.md", "table_d1.md", "table_d3.md", "table_d4.md"):
        assert (dest / table).read_text() == (out / table).read_text()

    moved = tmp_path / "elsewhere" / "rq3"  # another path: the evaluations name their policy's old folder
    shutil.copytree(dest, moved)
    rows = rq3.main(**{**kw, "out": str(moved)}, status=True)["status"]
    assert all(r["training"] == rq3.KEPT and r["evaluated"] and r["diagnosed"] for r in rows.values())
    again = rq3.main(**{**kw, "out": str(moved)})
    assert again["study"]["trained_now"] == again["study"]["evaluated_now"] == again["study"]["audited_now"] == []
    assert not list(moved.rglob("*.safetensors")) and not list(moved.rglob("*.npz"))
    for table in ("table_1.md", "table_d1.md", "table_d3.md", "table_d4.md"):
        assert (moved / table).read_text() == (out / table).read_text()

    # a kept run that lacks a product trains again, deterministically: to the same diagnostics
    name = rq3.run_name("vision", 1)
    (moved / "diagnostics" / f"{name}.json").unlink()
    third = rq3.main(**{**kw, "out": str(moved)})
    assert third["study"]["trained_now"] == third["study"]["audited_now"] == [name]
    assert third["study"]["evaluated_now"] == []
    assert (moved / "diagnostics" / f"{name}.json").read_text() == (out / "diagnostics" / f"{name}.json").read_text()
    assert (moved / "table_d3.md").read_text() == (out / "table_d3.md").read_text()


def test_export_refuses_a_folder_it_would_clobber(study, tmp_path):
    out, kw, _ = study
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "mine.txt").write_text("keep")
    with pytest.raises(UserError, match="not an earlier export"):
        rq3.main(**kw, export=str(tmp_path / "notes"))
    assert (tmp_path / "notes" / "mine.txt").read_text() == "keep"
    with pytest.raises(UserError, match="outside the study folder"):
        rq3.main(**kw, export=str(out / "export"))
    with pytest.raises(UserError, match="--status / --export"):
        rq3.main(**kw, export=str(tmp_path / "x"), status=True)


def test_generated_demonstrations_instructions_are_read_from_their_tasks(study):
    """Figure D.2's instructions without the files (training_instructions) are the files' own, in order."""
    from predroute.data.hdf5 import describe
    from predroute.policies.data import policy_data_paths

    cfg = rq3.run_config("smoke", "none", SEEDS[0], None, "strict")
    in_files = list(dict.fromkeys(info.instruction for p in policy_data_paths(cfg) for info in describe(p)))
    assert len(in_files) > 1 and rq3.training_instructions(cfg) == in_files


def test_the_committed_cpu_export_is_read_at_head_and_gives_its_tables(tmp_path, monkeypatch):
    """docs/results/rq3_cpu/study, copied into an --out, is read by the code at HEAD: nothing trains,
    evaluates, diagnoses or generates demonstrations, and every committed table comes out byte for byte."""
    import shutil
    from pathlib import Path

    committed = Path(__file__).resolve().parents[1] / "docs" / "results" / "rq3_cpu" / "study"
    names = json.loads((committed / "export.json").read_text())["runs"]
    keys = [name.rsplit("_seed", 1) for name in names]
    variants = list(dict.fromkeys(v for v, _ in keys))
    seeds = sorted({int(s) for _, s in keys})
    cache = tmp_path / "cache"
    monkeypatch.setenv("PREDROUTE_CACHE", str(cache))
    out = tmp_path / "rq3"
    shutil.copytree(committed, out)
    kw = dict(preset="cpu", seeds=seeds, variants=variants, grasp="centring", out=str(out), jobs=1)
    rows = rq3.main(**kw, status=True)["status"]  # first, so a missing file fails here instead of retraining
    rows = {name: rows[name] for name in names}  # midway through a study, the other planned runs are not there
    assert all(r["training"] == rq3.KEPT and r["evaluated"] and r["diagnosed"] for r in rows.values()), rows
    complete = len(names) == len(variants) * len(seeds)
    res = rq3.main(**kw, finished_only=not complete)  # an export of part of the seeds: --finished-only
    assert res["study"]["trained_now"] == res["study"]["evaluated_now"] == res["study"]["audited_now"] == []
    assert not cache.exists() or not any(cache.rglob("*"))  # no demonstrations were generated
    tables = sorted(path.name for path in out.glob("table_*.md"))  # table_d5.md with both M = N variants
    assert tables == sorted(path.name for path in committed.glob("table_*.md"))
    assert {"table_1.md", "table_d1.md", "table_d3.md", "table_d4.md"} <= set(tables)
    for table in tables:
        assert (out / table).read_text() == (committed / table).read_text(), table
    assert res["table_1"] == json.loads((committed / "results.json").read_text())["table_1"]
