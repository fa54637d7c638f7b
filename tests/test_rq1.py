"""The RQ1 study end to end at smoke scale: train both interfaces, then decoder, probes and rank."""

import json

import pytest

from predroute.cli import main as cli
from predroute.errors import UserError
from predroute.studies import rq1


def test_smoke_study_writes_results_tables_and_figures_and_reuses_runs(tmp_path, capsys):
    out = tmp_path / "rq1"
    assert cli(["study", "rq1", "--preset", "smoke", "--seeds", "0", "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    agg = results["aggregate"]
    assert set(agg["decoder"]) == {"vision", "special"}
    # every table cell of B.2 / B.3 is backed by a finite number
    for model in ("vision", "special"):
        g = agg["decoder"][model]["all"]["gap_closure"]["mean"]
        assert g == g  # not NaN
    streams = agg["probes"]
    assert {"vision/visual", "special/visual", "special/special"} <= set(streams)
    for name in ("table_b2.md", "table_b3.md"):
        assert "Vision" in (out / name).read_text()
    for name in ("decoded_forecasts.png", "probe_radar.png", "effective_rank.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    # the output says how many tokens the effective rank used
    assert "tokens" in json.dumps(agg["rank"])
    # results.json names the commit and the full config of every run, the decoder and the probes
    prov = results["provenance"]
    assert "commit" in prov and set(prov["configs"]) >= {"decoder", "probes", "scale", "runs"}
    assert set(prov["configs"]["runs"]) == {p.name for p in (out / "runs").iterdir()}
    assert prov["configs"]["runs"]["vision_learned_ema_seed0"]["model"]["interface"] == "vision"
    assert results["skipped"] == {}
    # a second call reuses the finished runs and the cached diagnostics: no weights are rewritten
    weights = sorted((out / "runs").glob("*/final/model.safetensors"))
    assert len(weights) == 2
    before = [w.stat().st_mtime_ns for w in weights]
    assert cli(["study", "rq1", "--preset", "smoke", "--seeds", "0", "--out", str(out)]) == 0
    assert [w.stat().st_mtime_ns for w in weights] == before


def test_bad_positions_is_a_user_error(capsys):
    assert cli(["study", "rq1", "--preset", "smoke", "--positions", "sinusoidal"]) == 2
    assert "--positions" in capsys.readouterr().err


@pytest.mark.parametrize("interface", rq1.INTERFACES)
def test_rope_control_anchors_special_tokens(interface):
    cfg = rq1.run_config("smoke", interface, 0, None, "ema", "rope")
    assert cfg.model.positions == "rope"
    assert cfg.model.special_index == ("learned" if interface == "vision" else "anchored")


def test_parallel_training_and_diagnostics_equal_one_process(tmp_path):
    """--jobs 2 trains and diagnoses each run in one worker process (the diagnosis right after the
    training, logged to RUN/train.log); the results must not depend on it."""
    one = rq1.main(preset="smoke", seeds=(0,), out=str(tmp_path / "one"), jobs=1)
    two = rq1.main(preset="smoke", seeds=(0,), out=str(tmp_path / "two"), jobs=2)
    assert json.dumps(one["aggregate"], sort_keys=True) == json.dumps(two["aggregate"], sort_keys=True)
    for run in (tmp_path / "two" / "runs").iterdir():
        log = (run / "train.log").read_text()
        assert f"diagnosing {run.name}" in log
        assert (tmp_path / "two" / "diagnostics" / run.name / "diagnostics.json").is_file()


def test_small_real_set_runs_and_states_what_it_could_not_compute(tmp_path):
    """Ten episodes hold out one (every tenth): the decoder and the probes cannot be fit and scored on
    disjoint held-out episodes, so the study says so and still trains and ranks both models."""
    data = tmp_path / "ten.hdf5"
    assert cli(["data", "generate", "--suite", "object", "--episodes", "10", "--size", "64", "--out", str(data)]) == 0
    out = tmp_path / "rq1"
    assert cli(["study", "rq1", "--preset", "smoke", "--seeds", "0", "--data", str(data), "--jobs", "1",
                "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert set(results["skipped"]) == {"decoder", "probes"}
    assert "holds out 1" in results["skipped"]["decoder"]
    assert results["aggregate"]["decoder"]["vision"] is None
    assert results["aggregate"]["rank"]["vision/visual"]["mean"] > 0
    assert "not computed" in (out / "table_b2.md").read_text()
    assert "Probes: not computed" in (out / "table_b3.md").read_text()
    assert not (out / "decoded_forecasts.png").exists()


def _fake_results(rank_v, rank_s, gap_v=None, gap_s=None, seeds=(0, 1)):
    stat = lambda m: {"mean": m, "std": 0.0, "seeds": [m] * len(seeds)}
    dec = lambda g: None if g is None else {"all": {k: stat(g) for k in ("gap_closure", "gap_closure_moving",
                                                                         "decoded_change_slope", "oracle_change_slope")}}
    probes = {c: {p: {"near": stat(0.5), "tail": stat(None)} for p in ("position", "identity", "displacement", "action", "geometry")}
              for c in ("vision/visual", "special/visual", "special/special")}
    return {"study": {"seeds": list(seeds), "data": None},
            "aggregate": {"rank": {"vision/visual": stat(rank_v), "special/visual": stat(rank_s), "special/special": stat(1.0)},
                          "decoder": {"vision": dec(gap_v), "special": dec(gap_s)}, "probes": probes}}


def test_sources_side_by_side_states_orderings_and_agreement(tmp_path):
    from predroute.studies import rq1_sources

    for name, res in {"tab": _fake_results(12.0, 22.0, 0.1, 0.2), "lib": _fake_results(17.0, 4.0)}.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps(res))
    data = rq1_sources.main((f"tabletop={tmp_path / 'tab'}", f"libero={tmp_path / 'lib'}"), out=str(tmp_path / "out"))
    rank = data["orderings"]["rank (vision/visual vs special/visual)"]
    assert rank == {"tabletop": "<", "libero": ">", "paper": ">", "sources_agree": "no"}
    gap = data["orderings"]["gap_closure (vision vs special)"]
    assert gap["tabletop"] == "<" and gap["libero"] is None and gap["sources_agree"] == "n/a"
    assert data["orderings"]["position (vision/visual vs special/visual)"]["tabletop"] == "="
    text = (tmp_path / "out" / "side_by_side.md").read_text()
    assert "| Effective rank, vision-token visual | 12.0 ± 0.0 | 17.0 ± 0.0 | 36.0 ± 0.5 |" in text
    assert "10.0 ± 0.0" in text  # gap closure shown in percent
    with pytest.raises(UserError, match="LABEL=DIR"):
        rq1_sources.main(("no-label",))


def test_sources_side_by_side_marks_decoder_rows_when_the_decoders_differ(tmp_path):
    """Gap closure and slopes are readings of the decoder: two sources fitted with different decoder
    configs get their decoder comparisons marked, and the note names the differing field."""
    from predroute.studies import rq1_sources

    def with_decoder(res, steps):
        return {**res, "provenance": {"commit": "abc", "configs": {"decoder": {"steps": steps, "batch_size": 32}}}}

    for name, steps in {"tab": 3200, "lib": 800, "same": 3200}.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps(with_decoder(_fake_results(12.0, 4.0, 0.3, 0.1), steps)))
    data = rq1_sources.main((f"tabletop={tmp_path / 'tab'}", f"libero={tmp_path / 'lib'}"), out=str(tmp_path / "out"))
    assert data["decoder_configs_differ"] == ["steps"]
    assert data["orderings"]["gap_closure (vision vs special)"]["sources_agree"] == "yes (decoders differ)"
    assert data["orderings"]["rank (vision/visual vs special/visual)"]["sources_agree"] == "yes"
    text = (tmp_path / "out" / "side_by_side.md").read_text()
    assert "steps: tabletop 3200, libero 800" in text
    same = rq1_sources.main((f"a={tmp_path / 'tab'}", f"b={tmp_path / 'same'}"), out=str(tmp_path / "out2"))
    assert same["decoder_configs_differ"] == []
    assert same["orderings"]["gap_closure (vision vs special)"]["sources_agree"] == "yes"


def test_recalibrated_decoder_preset_recomputes_cached_diagnostics(tmp_path, monkeypatch):
    """The cache key holds the decoder's config, not only its preset name."""
    import dataclasses

    from predroute.diagnostics import decoder

    out = tmp_path / "rq1"
    args = ["study", "rq1", "--preset", "smoke", "--seeds", "0", "--jobs", "1", "--out", str(out)]
    assert cli(args) == 0
    record = out / "diagnostics" / "vision_learned_ema_seed0" / "diagnostics.json"
    first = record.stat().st_mtime_ns
    assert cli(args) == 0
    assert record.stat().st_mtime_ns == first  # same decoder: reused
    monkeypatch.setitem(decoder.PRESETS, "smoke", dataclasses.replace(decoder.PRESETS["smoke"], steps=9))
    assert cli(args) == 0
    assert record.stat().st_mtime_ns != first  # recalibrated: recomputed
    assert json.loads(record.read_text())["cache_key"]["decoder"]["steps"] == 9
