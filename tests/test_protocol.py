"""The blind real-robot protocol (Appendix E.2): sheets stay blind, scoring un-blinds correctly,
malformed logs fail with the row and column, and docs/protocol.md runs as written."""

import csv
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from predroute.cli import main
from predroute.errors import UserError
from predroute.stats.protocol import read_blocks, write_sheets
from predroute.stats.scoring import pairwise_sign_tests, read_key, read_trials, stage_counts, success_table

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ["baseline_policy", "vision_token_policy", "special_sixteen"]


def _blocks(tmp_path: Path, n_id=3, n_blur=3, n_pot=2) -> Path:
    rows = ["block,condition,instruction,layout_id,reference_photo"]
    rows += [f"id{i},id,pick up the red block,L{i},photo{i}.jpg" for i in range(n_id)]
    rows += [f"blur{i},blur,pick up the red block,B{i}," for i in range(n_blur)]
    rows += [f"pot{i},pot,open the pot and place the cup,P{i}," for i in range(n_pot)]
    path = tmp_path / "blocks.csv"
    path.write_text("\n".join(rows) + "\n")
    return path


def _template(out: Path) -> list[dict]:
    with (out / "trials_template.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def _write(path: Path, rows: list[dict]) -> Path:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return path


@pytest.mark.parametrize("fmt", ["md", "csv"])
def test_sheets_never_show_a_policy_name(tmp_path, fmt):
    out = tmp_path / "out"
    write_sheets(POLICIES, _blocks(tmp_path), trials=3, seed=1, out=out, fmt=fmt, stages=["lid"])
    handed_over = sorted((out / "sheets").glob(f"*.{fmt}")) + [out / "trials_template.csv"]
    assert len(handed_over) == 9
    for path in handed_over:
        text = path.read_text().lower()
        for name in POLICIES:
            assert name.lower() not in text, (name, path)
            for part in name.lower().split("_"):  # not even a fragment of a name ("vision", "baseline")
                if len(part) > 3:
                    assert part not in text, (part, path)
    key = json.loads((out / "key" / "key.json").read_text())
    assert "DO NOT GIVE" in key["warning"] and (out / "key" / "DO_NOT_SHARE.txt").exists()
    assert all(sorted(b["slots"].values()) == sorted(POLICIES) for b in key["blocks"])
    sheet = (out / "sheets" / f"id0.{fmt}").read_text()
    assert "pick up the red block" in sheet and "L0" in sheet and "photo0.jpg" in sheet


def test_sheets_rotate_order_match_noise_and_reassign_slots_per_block(tmp_path):
    out = tmp_path / "out"
    write_sheets(POLICIES, _blocks(tmp_path, 4, 4, 4), trials=3, seed=1, out=out)
    key = read_key(out / "key" / "key.json")
    rows = _template(out)
    for blk in key["blocks"]:
        mine = [r for r in rows if r["block"] == blk["block"]]
        assert len(mine) == 9
        firsts = [r["slot"] for r in mine if int(r["run"]) % 3 == 1]
        assert sorted(firsts) == sorted(blk["slots"])  # each slot runs first once in three trials
        for t in (1, 2, 3):
            seeds = {r["noise_seed"] for r in mine if r["trial"] == str(t)}
            assert seeds == {str(blk["noise_seeds"][t - 1])}  # matched noise within a trial
        assert len(set(blk["noise_seeds"])) == 3
    assignments = {tuple(b["slots"].values()) for b in key["blocks"]}
    assert len(assignments) > 1  # a slot label means a different policy from block to block
    again = tmp_path / "again"
    write_sheets(POLICIES, _blocks(tmp_path, 4, 4, 4), trials=3, seed=1, out=again)
    assert (again / "key" / "key.json").read_text() == (out / "key" / "key.json").read_text()
    other = tmp_path / "other"
    write_sheets(POLICIES, _blocks(tmp_path, 4, 4, 4), trials=3, seed=2, out=other)
    assert (other / "key" / "key.json").read_text() != (out / "key" / "key.json").read_text()


def _simulated_log(tmp_path: Path):
    """Policy 0 always succeeds, policy 1 never, policy 2 only in trial 1; the lid stage is
    reached by policy 0 and 2 on pot blocks only."""
    out = tmp_path / "out"
    write_sheets(POLICIES, _blocks(tmp_path), trials=3, seed=5, out=out, stages=["lid"])
    key = read_key(out / "key" / "key.json")
    slots = {b["block"]: b["slots"] for b in key["blocks"]}
    rows = _template(out)
    for r in rows:
        policy = slots[r["block"]][r["slot"]]
        r["success"] = {POLICIES[0]: "1", POLICIES[1]: "0", POLICIES[2]: "1" if r["trial"] == "1" else "0"}[policy]
        r["stage_lid"] = ("0" if policy == POLICIES[1] else "1") if r["block"].startswith("pot") else ""
    return _write(tmp_path / "trials.csv", rows), key, out


def test_score_recovers_the_true_assignment_from_the_key(tmp_path):
    trials, key, _ = _simulated_log(tmp_path)
    scored = read_trials(trials, key)
    table = success_table(scored, n_boot=500)
    assert list(table) == ["id", "blur", "pot", "OOD"]
    assert [table[c]["blocks"] for c in table] == [3, 3, 2, 5]
    for col in table.values():
        assert col[POLICIES[0]]["percent"] == 100 and col[POLICIES[0]]["low"] == 100
        assert col[POLICIES[1]]["percent"] == 0 and col[POLICIES[1]]["high"] == 0
        assert col[POLICIES[2]]["percent"] == pytest.approx(100 / 3)
    tests = pairwise_sign_tests(scored, "all")
    t = tests[f"{POLICIES[0]} vs {POLICIES[1]}"]
    assert (t["wins"], t["losses"], t["ties"]) == (8, 0, 0) and t["p"] == pytest.approx(2 / 2**8)
    ood = pairwise_sign_tests(scored, "OOD")[f"{POLICIES[1]} vs {POLICIES[2]}"]
    assert (ood["wins"], ood["losses"], ood["blocks"]) == (0, 5, 5)
    counts = stage_counts(scored)["lid"]
    assert counts == {POLICIES[0]: [6, 6], POLICIES[1]: [0, 6], POLICIES[2]: [6, 6]}


def test_score_cli_prints_table_e3_layout_and_writes_results(tmp_path, capsys):
    trials, _, out = _simulated_log(tmp_path)
    rc = main(["protocol", "score", str(trials), "--key", str(out / "key" / "key.json"),
               "--out", str(tmp_path / "score"), "--n-boot", "200"])
    printed = capsys.readouterr().out
    assert rc == 0
    assert "| Policy | id (3) | blur (3) | pot (2) | OOD (5) |" in printed
    assert f"| {POLICIES[0]} | 100 [100, 100] |" in printed
    assert f"| {POLICIES[1]} | 0 [0, 0] |" in printed
    results = json.loads((tmp_path / "score" / "results.json").read_text())
    assert results["success"]["OOD"][POLICIES[2]]["percent"] == pytest.approx(100 / 3)
    assert (tmp_path / "score" / "table.md").read_text() == printed


def _edit(tmp_path, trials: Path, row: int, column: str, value: str) -> Path:
    """Set `column` on file row `row` (the header is row 1)."""
    with trials.open(newline="") as f:
        rows = list(csv.DictReader(f))
    rows[row - 2][column] = value
    return _write(tmp_path / f"bad_{column}.csv", rows)


@pytest.mark.parametrize(
    "row, column, value, message",
    [
        (5, "success", "maybe", "row 5, column 'success'"),
        (4, "slot", "Z", "row 4, column 'slot'"),
        (7, "trial", "4", "row 7, column 'trial'"),
        (3, "trial", "x", "row 3, column 'trial'"),
        (6, "block", "nowhere", "row 6, column 'block'"),
        (2, "noise_seed", "12", "row 2, column 'noise_seed'"),
        (70, "stage_lid", "2", "row 70, column 'stage_lid'"),
    ],
)
def test_malformed_trials_name_row_and_column(tmp_path, row, column, value, message):
    trials, key, _ = _simulated_log(tmp_path)
    bad = _edit(tmp_path, trials, row, column, value)
    with pytest.raises(UserError, match=re.escape(message)):
        read_trials(bad, key)


def test_duplicate_missing_and_header_errors(tmp_path, capsys):
    trials, key, out = _simulated_log(tmp_path)
    lines = trials.read_text().splitlines()
    dup = tmp_path / "dup.csv"
    dup.write_text("\n".join(lines + [lines[3]]) + "\n")
    with pytest.raises(UserError, match=rf"row {len(lines) + 1}, column 'trial': duplicate run .* row 4"):
        read_trials(dup, key)
    short = tmp_path / "short.csv"
    short.write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(UserError, match="1 run\\(s\\) missing"):
        read_trials(short, key)
    scored = read_trials(short, key, allow_missing=True)  # that block keeps its other runs
    assert success_table(scored, n_boot=50)["id"]["blocks"] == 3
    nohead = tmp_path / "nohead.csv"
    nohead.write_text(lines[0].replace("success", "outcome") + "\n" + "\n".join(lines[1:]) + "\n")
    rc = main(["protocol", "score", str(nohead), "--key", str(out / "key" / "key.json")])
    assert rc == 2 and "row 1 (header): missing column(s) ['success']" in capsys.readouterr().err


def test_bad_blocks_and_policies_are_refused(tmp_path):
    path = tmp_path / "blocks.csv"
    path.write_text("block,condition,instruction,layout_id\nb1,id,pick,L1\nb2,blur,,L2\n")
    with pytest.raises(UserError, match="row 3, column 'instruction'"):
        read_blocks(path)
    path.write_text("block,condition,instruction,layout_id,ood\nb1,id,pick,L1,1\nb1,blur,pick,L2,\n")
    with pytest.raises(UserError, match="row 3, column 'block': duplicate"):
        read_blocks(path)
    path.write_text("block,condition,instruction,layout_id,ood\nb1,id,pick,L1,maybe\n")
    with pytest.raises(UserError, match="row 2, column 'ood'"):
        read_blocks(path)
    path.write_text("block,condition,instruction,layout_id,ood\nb1,id,pick,L1,1\nb2,blur,pick,L2,\nb3,id,pick,L3,\n")
    assert [b.ood for b in read_blocks(path)] == [True, True, False]
    with pytest.raises(UserError, match="slot label"):
        write_sheets(["K", "other"], path, 3, 0, tmp_path / "o")
    with pytest.raises(UserError, match="duplicate"):
        write_sheets(["a1", "a1"], path, 3, 0, tmp_path / "o")


# ----------------------------------------------------------------------------- docs/protocol.md

def _doc_blocks(text: str) -> list[tuple[str, str, str]]:
    """(kind, argument, fenced body) for every `<!-- doctest:KIND ARG -->` marker."""
    pattern = re.compile(r"<!-- doctest:(\w+)\s*(\S*)\s*-->\s*\n```[a-z]*\n(.*?)\n```", re.S)
    return [(m.group(1), m.group(2), m.group(3)) for m in pattern.finditer(text)]


def test_documented_protocol_commands_run_and_print_what_the_doc_shows(tmp_path):
    doc = (ROOT / "docs" / "protocol.md").read_text()
    blocks = _doc_blocks(doc)
    assert [k for k, _, _ in blocks] == ["run", "file", "run", "run", "output", "python"]
    shutil.copytree(ROOT / "examples", tmp_path / "examples")
    prelude = f'set -e\nPY="{sys.executable}"\npredroute() {{ "$PY" -m predroute.cli "$@"; }}\npython() {{ "$PY" "$@"; }}\n'
    last = None
    for kind, arg, body in blocks:
        if kind == "run":
            last = subprocess.run(["bash", "-c", prelude + body], cwd=tmp_path, capture_output=True, text=True)
            assert last.returncode == 0, (body, last.stderr)
        elif kind == "output":
            assert last.stdout.rstrip() == body.rstrip()
        elif kind == "file":
            assert (tmp_path / arg).read_text().rstrip() == body.rstrip()
        elif kind == "python":  # the snippet runs, and every "expr  # value" comment holds
            checks = [ln.split("  #")[0].strip() + " == " + ln.split("# ")[-1]
                      for ln in body.splitlines() if "  # " in ln and not ln.startswith(("table =", "#"))]
            code = body + "\nfrom predroute.stats import Interval\n" + "\n".join(f"assert {c}" for c in checks)
            res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True)
            assert res.returncode == 0, res.stderr
    # the committed log is the simulated one, and it is a complete, valid log for the key
    key = read_key(tmp_path / "demo" / "key" / "key.json")
    scored = read_trials(ROOT / "examples" / "protocol" / "trials.csv", key)
    assert not np.isnan(scored.success).any()
