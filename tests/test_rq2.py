"""The RQ2 study's specs and its initialization part (the trained parts run in `predroute study rq2`)."""

import json

import numpy as np
import pytest

from predroute.studies import rq2


@pytest.mark.parametrize("part", rq2.PARTS)
def test_every_condition_builds_a_valid_config(part):
    from predroute.models.forecast import build_model

    conds = rq2.conditions(part)
    keys = [f"{c.group}: {c.name}" for c in conds]
    assert len(set(keys)) == len(keys) and len({rq2.slug(c) for c in conds}) == len(conds)
    for cond in conds:
        cfg = rq2.run_config("smoke", cond, seed=3, steps=4)
        shuffled = "shuffle" in (cfg.model.readout_route, cfg.model.attn_route)
        # the permutation stream follows the seed; unshuffled rows keep the preset's, so they equal RQ1 runs
        assert cfg.seed == 3 and cfg.steps == 4 and cfg.model.route_seed == (3 if shuffled else 0)
        for k, v in cond.model.items():
            assert getattr(cfg.model, k) == v
        build_model(cfg.model, seed=0)  # the model of every row exists


def test_backward_part_is_the_appendix_c3_grid():
    conds = rq2.conditions("backward")
    routed = [c for c in conds if c.group != "References"]
    assert {(c.model["untied"], c.model["attn_route"]) for c in routed} == {
        (u, r) for u in (True, False) for r in ("native", "block", "shuffle")}
    assert all(c.model["positions"] == "rope" and c.model["special_index"] == "anchored" for c in routed)
    pool = {c.model.get("readout_route", "native") for c in rq2.conditions("pool")}
    assert pool == {"native", "pool16", "pool4", "pool1", "shuffle", "block"}
    assert [c.path_off for c in rq2.conditions("aligned")] == [False, True, True, True, False]


def test_credit_part_writes_table_c1_and_credit_maps(tmp_path, capsys):
    res = rq2.main(part="credit", preset="smoke", seeds=(0,), out=str(tmp_path))
    rows = res["rows"]
    assert rows["Special-token"]["share"]["mean"] == pytest.approx(1 / 16, abs=0.005)
    assert rows["Vision-token"]["share"]["mean"] > 3 * rows["Shuffled route"]["share"]["mean"]
    # the aligned path raises the special-token share monotonically in gamma at initialization
    g = [rows[f"gamma={x:g}"]["share"]["mean"] for x in rq2.GAMMAS]
    assert rows["Special-token"]["share"]["mean"] < g[0] < g[1] < g[2]
    table = (tmp_path / "table_credit.md").read_text()
    assert "| Vision-token |" in table and "0.673 ± 0.041" in table
    written = json.loads((tmp_path / "results_credit.json").read_text())
    assert written["study"]["part"] == "credit"
    assert "commit" in written["provenance"]  # and every audited config, by condition and seed
    assert len(written["provenance"]["configs"]["runs"]) == len(rows) * len(written["study"]["seeds"])
    for name in ("credit_maps.png", "region_routing.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
    # off a terminal the progress bar is off: one line per audited model instead
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("credit at initialization:")]
    assert len(lines) == len(rows) and "credit at initialization: Vision-token, seed 0 (" in "".join(lines)
    assert lines[-1].split("(")[1].startswith(f"{len(rows)}/{len(rows)},")


def test_credit_part_in_worker_processes_equals_one_process(tmp_path):
    one = rq2.main(part="credit", preset="smoke", seeds=(0, 1), out=str(tmp_path / "one"), jobs=1)["rows"]
    two = rq2.main(part="credit", preset="smoke", seeds=(0, 1), out=str(tmp_path / "two"), jobs=2)["rows"]
    assert one.keys() == two.keys()
    for name in one:
        for metric in ("share", "rank", "shuffled"):  # each seed's value, in seed order
            assert two[name][metric]["seeds"] == pytest.approx(one[name][metric]["seeds"], rel=1e-5), (name, metric)


def test_trained_tables_group_rows_and_show_missing_as_dashes():
    cell = lambda *v: rq2.seed_stats(list(v))
    rows = {}
    for group in ("Untied special-token stream", "Shared block weights"):
        for name in ("Native credit", "Credit blocked"):
            rows[f"{group}: {name}"] = {"name": name, "group": group, **{k: cell(0.5, 0.7) for k in rq2.METRICS}}
    rows["Shared block weights: Credit blocked"]["gap_on"] = cell(None)
    table = rq2.table_backward({"study": {"seeds": [0, 1], "preset": "smoke"}, "rows": rows})
    lines = table.splitlines()
    blank = " |" * 7  # one empty cell per column
    assert lines.index("| *Untied special-token stream* |" + blank) < lines.index("| *Shared block weights* |" + blank)
    assert sum(line.startswith("| Native credit |") for line in lines) == 2
    assert "| Native credit | 60.0 ± 14.1 |" in table  # gap closure in percent, std with ddof = 1
    assert "| Credit blocked | -- |" in table


def test_pool_part_trains_in_parallel_and_writes_table_c5(tmp_path):
    res = rq2.main(part="pool", preset="smoke", seeds=(0,), out=str(tmp_path), steps=2, jobs=2)
    conds = rq2.conditions("pool")
    assert [r["name"] for r in res["rows"].values()] == [c.name for c in conds]
    for cond in conds:
        assert (rq2.run_dir_of(tmp_path, "pool", cond, 0, steps=2) / "final" / "model.safetensors").is_file()
    # Pool-1 delivers one global mean to every patch: its credit at initialization is at chance
    assert res["rows"]["Pool-1"]["init_share"]["mean"] == pytest.approx(1 / 16, abs=0.02)
    assert "| Pool-16 |" in (tmp_path / "table_pool.md").read_text()
    # every record carries its decoder's oracle-change slope, the calibration a gap closure is read against
    assert all(np.isfinite(row["oracle_slope"]["mean"]) for row in res["rows"].values())
    assert "Oracle slope |" in (tmp_path / "table_pool.md").read_text().splitlines()[2]
    assert (tmp_path / "summary_pool.png").read_bytes()[:4] == b"\x89PNG"
    run = rq2.run_dir_of(tmp_path, "pool", conds[0], 0, steps=2).name  # a worker's log says what it did
    log = (tmp_path / "logs" / "pool" / f"{run}.log").read_text()
    assert f"train {run}: step 2/2" in log and f"{run}: record written" in log, log


def test_a_record_carries_its_own_decoders_oracle_slope(tmp_path, monkeypatch):
    from predroute.diagnostics import decoder
    from predroute.studies.rq1 import SCALES, load_study_data
    from predroute.train import train

    fits = []

    def run_decoder(*args, **kwargs):
        fits.append(decoder_run(*args, **kwargs))
        return fits[-1]

    decoder_run = decoder.run_decoder
    monkeypatch.setattr(decoder, "run_decoder", run_decoder)
    gamma = next(c for c in rq2.conditions("aligned") if c.path_off)
    cfg = rq2.run_config("smoke", gamma, seed=0, steps=2)
    run_dir = train(cfg, tmp_path / "run")
    rec = rq2.diagnose(run_dir, cfg, gamma, load_study_data(cfg), SCALES["smoke"], "cpu", "aligned")
    assert len(fits) == 2  # path on, then off with the same decoder: one slope per record
    fit = fits[0]["metrics"]["splits"]["all"]
    assert rec["oracle_slope"] == fit["oracle_change_slope"] != fit["decoded_change_slope"]


def test_finished_runs_with_an_equal_config_are_copied_not_retrained(tmp_path):
    from predroute.train import train
    from predroute.train.loop import is_finished_run_of

    vision = next(c for c in rq2.conditions("pool") if c.name == "Vision-token")
    cfg = rq2.run_config("smoke", vision, seed=0, steps=2)
    source = train(cfg, tmp_path / "rq1" / "runs" / "vision_seed0")
    same = rq2.run_dir_of(tmp_path / "rq2", "aligned", vision, 0)
    other_cfg = rq2.run_config("smoke", vision, seed=1, steps=2)
    other = rq2.run_dir_of(tmp_path / "rq2", "aligned", vision, 1)
    rq2.copy_equal_runs([(same, cfg), (other, other_cfg)], [tmp_path / "rq2", tmp_path / "rq1"])
    assert is_finished_run_of(same, cfg) and not other.exists()  # another seed is another run
    assert (same / "final" / "model.safetensors").read_bytes() == (source / "final" / "model.safetensors").read_bytes()
    assert not (same / "checkpoints").exists() and (same / "reused_from.txt").read_text().strip() == str(source.resolve())
    assert not is_finished_run_of(same, other_cfg)


def test_cached_records_of_another_version_are_recomputed(tmp_path):
    key = {"scale": {"decoder": "smoke"}, "version": rq2.RECORD_VERSION}
    path = tmp_path / "r.json"
    path.write_text(json.dumps({"scale": {"decoder": "smoke"}, "gap_on": 0.5}))  # written before versions
    assert rq2._read_json(path, key) is None
    path.write_text(json.dumps({**key, "gap_on": 0.5}))
    assert rq2._read_json(path, key) == {"gap_on": 0.5}


def test_a_reused_run_takes_the_record_of_its_twin_in_another_part(tmp_path, monkeypatch):
    calls = []

    def fake_diagnose(run_dir, cfg, cond, data, scale, device, part):
        calls.append((part, run_dir.name))
        return {"gap_on": 0.25, "rank": 3.0, **({"gap_off": 0.1} if cond.path_off else {})}

    monkeypatch.setattr(rq2, "diagnose", fake_diagnose)
    monkeypatch.setattr(rq2, "init_audit", lambda cfg, seed, clips: {"share": 0.5})
    vision = next(c for c in rq2.conditions("pool") if c.name == "Vision-token")
    gamma = next(c for c in rq2.conditions("aligned") if c.path_off)
    rq2.trained_part("pool", [vision], "smoke", (0,), tmp_path, 2, "cpu", jobs=1, reuse_from=[tmp_path])
    out = rq2.trained_part("aligned", [vision, gamma], "smoke", (0,), tmp_path, 2, "cpu", jobs=1,
                           reuse_from=[tmp_path])
    # the vision run was copied from the pool part with its record; only the aligned gamma row is diagnosed
    assert calls == [("pool", "vision-token_steps2_seed0"), ("aligned", "gamma-0-05_steps2_seed0")]
    assert out["rows"]["Vision-token"]["gap_on"]["mean"] == 0.25


def test_diagonal_attention_counts_per_block_the_special_tokens_that_peak_at_their_own_patch():
    import torch

    n, b = 4, 3

    class Planted:  # block 0: every special token i peaks at patch i; block 1: at patch i + 1; block 2: half
        cfg = type("Cfg", (), {"num_patches": n})()

        def attention_maps(self, images):
            def block(target):
                p = torch.full((len(images), 2, 2 * n, 2 * n), 0.01)
                p[:, :, torch.arange(n, 2 * n), target] = 1.0
                return p

            i = torch.arange(n)
            return [block(i), block((i + 1) % n), block(torch.where(i < n // 2, i, (i + 1) % n))]

    by_block = rq2.diagonal_attention_by_block(Planted(), torch.zeros(b * 5, 3, 8, 8), batch=4)
    assert by_block == pytest.approx([1.0, 0.0, 0.5])

    class NoSpecials(Planted):
        def attention_maps(self, images):
            return [torch.ones(len(images), 2, n, n)]

    with pytest.raises(rq2.UserError, match="M = N"):
        rq2.diagonal_attention_by_block(NoSpecials(), torch.zeros(2, 3, 8, 8))


def test_conditions_select_rows_by_slug_or_table_label_in_table_order(tmp_path):
    chosen = rq2.select_conditions("backward", ("shared-block-weights-credit-blocked",
                                                "Untied special-token stream: Native credit"))
    assert [(c.group, c.name) for c in chosen] == [("Untied special-token stream", "Native credit"),
                                                   ("Shared block weights", "Credit blocked")]
    assert rq2.select_conditions("pool") == rq2.conditions("pool")
    with pytest.raises(rq2.UserError, match="'native' not a condition of part 'backward'.*untied-special"):
        rq2.main(part="backward", preset="smoke", out=str(tmp_path / "s"), conditions=("native",))
    assert not (tmp_path / "s").exists()
