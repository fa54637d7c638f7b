"""benchmarks/preset_sensitivity.py: its aligned-path runs are RQ2's runs with only the variant's fields
changed, so a steps variant of gamma = 1 answers whether the study's gamma = 1 rank is the preset's length."""

import dataclasses
import importlib.util
from pathlib import Path

import pytest


def _bench():
    path = Path(__file__).parents[1] / "benchmarks" / "preset_sensitivity.py"
    spec = importlib.util.spec_from_file_location("preset_sensitivity", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_aligned_variant_is_the_rq2_run_config_with_the_variant_fields():
    from predroute.studies import rq1, rq2

    bench = _bench()
    study = next(c for c in rq2.conditions("aligned") if c.model.get("gamma") == 1.0)
    assert bench.variant_config("base", "gamma=1", 2, None, "cpu") == rq2.run_config("cpu", study, 2)
    long = bench.variant_config("steps2000", "gamma=1", 2, None, "cpu")
    assert (long.steps, long.warmup, long.model.gamma, long.model.interface) == (2000, 100, 1.0, "aligned")
    assert dataclasses.replace(long, steps=1000, warmup=200) == rq2.run_config("cpu", study, 2)
    # RQ1's interfaces are what they were, and a data folder reaches the aligned runs too
    assert bench.variant_config("base", "special", 0, None, "cpu") == rq1.run_config("cpu", "special", 0, None, "ema", "learned")
    assert bench.variant_config("base", "gamma=0.2", 0, "data/x", "cpu").data == "data/x"
    assert bench.run_name("steps2000", "gamma=0.2", 1) == "steps2000_gamma-0.2_seed1"
    with pytest.raises(ValueError, match="gamma=G"):
        bench.aligned_gamma("gamma=strong")
    with pytest.raises(ValueError, match="'pooled'"):
        bench.aligned_gamma("pooled")


def test_rank_table_has_a_column_per_interface_and_the_ratio_only_for_vision_and_special():
    bench = _bench()
    row = lambda rank, steps=1000: {"rank": rank, "steps": steps, "batch": 64, "warmup": 200}
    rows = {("base", "vision", 0): row(18.0), ("base", "special", 0): row(6.0), ("base", "gamma=1", 0): row(3.5),
            ("steps2000", "gamma=1", 0): row(7.25, 2000)}
    both = bench.rank_table(rows, ["base"], ["vision", "special"], [0])
    assert both.splitlines()[2] == "| base | 1000 | 64 | 200 | 0 | 18.0 | 6.0 | 3.00 |"
    aligned = bench.rank_table(rows, ["base", "steps2000"], ["gamma=1"], [0])
    assert "ratio" not in aligned and aligned.splitlines()[3] == "| steps2000 | 2000 | 64 | 200 | 0 | 7.2 |"


def test_log_summary_reads_the_last_record_and_the_residual_every_thousand_steps():
    bench = _bench()
    log = [{"step": k, "loss": 1.0 / k, "residual_norm": float(k)} for k in range(100, 2100, 100)]
    log[9].pop("residual_norm")  # step 1000 logged without it: left out, not a None
    summary = bench.log_summary(log)
    assert summary["final_loss"] == 1.0 / 2000 and summary["final_residual_norm"] == 2000.0
    assert summary["residual_norm_by_step"] == {2000: 2000.0}
    assert bench.log_summary(log, every=500)["residual_norm_by_step"] == {500: 500.0, 1500: 1500.0, 2000: 2000.0}
    assert bench.log_summary([]) == {"final_loss": None, "final_residual_norm": None, "residual_norm_by_step": {}}


def test_a_smoke_variant_run_reports_its_own_last_logged_step(tmp_path, monkeypatch):
    import json

    from predroute.train.presets import get_preset

    monkeypatch.setenv("PREDROUTE_CACHE", str(tmp_path / "cache"))
    row = _bench().train_and_rank("base", "gamma=1", 0, None, str(tmp_path / "out"), preset="smoke")
    lines = (tmp_path / "out" / "runs" / "base_gamma-1_seed0" / "metrics.jsonl").read_text().splitlines()
    last = json.loads(lines[-1])
    assert row["steps"] == get_preset("smoke").steps == last["step"]
    assert row["final_loss"] == last["loss"] and row["final_residual_norm"] == last["residual_norm"] > 0
    assert 0 < row["rank"] <= row["n_tokens"]
