"""`predroute report`: results.json files from run and study folders become one Markdown and one
self-contained HTML report with their numeric values, Markdown tables and figures."""

import base64
import json
import struct
import zlib
from pathlib import Path

import pytest

from predroute.cli import main
from predroute.errors import UserError
from predroute.report import collect, flatten


def _png(path: Path, rgb=(255, 0, 0)) -> bytes:
    """A valid 2x2 PNG, written without an imaging library."""
    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))
    raw = b"".join(b"\x00" + bytes(rgb) * 2 for _ in range(2))
    data = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 2, 2, 8, 2, 0, 0, 0)) + \
        chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return data


def _runs(tmp_path: Path) -> Path:
    study = tmp_path / "study"
    a, b = study / "seed0" / "run_a", study / "seed1" / "run_b"
    a.mkdir(parents=True)
    b.mkdir(parents=True)
    (a / "results.json").write_text(json.dumps(
        {"gap_closure": 0.41, "probe": {"position": 0.8, "identity": 0.95}, "name": "vision", "ok": True,
         "curve": list(range(100)), "ci": [0.3, 0.2, 0.5]}))
    (b / "results.json").write_text(json.dumps({"gap_closure": -0.1, "probe": {"position": 0.6}, "steps": 4000}))
    (a / "table.md").write_text("| variant | share |\n|---|---|\n| vision | 0.61 |\n")
    _png(b / "figures" / "credit.png")
    return study


def test_flatten_keeps_numeric_leaves_only():
    flat = flatten({"a": 1, "b": {"c": 2.5, "d": "x", "e": True}, "f": [1, 2], "g": list(range(50)), "h": None})
    assert flat == {"a": 1, "b.c": 2.5, "f[0]": 1, "f[1]": 2}


def test_report_on_two_run_folders(tmp_path, capsys):
    study = _runs(tmp_path)
    out = tmp_path / "reports" / "report.md"
    assert main(["report", str(study / "seed0"), str(study / "seed1"), "--out", str(out)]) == 0
    assert "2 result file(s), 1 table(s), 1 figure(s)" in capsys.readouterr().out
    md = out.read_text()
    assert "| key | seed0/run_a | seed1/run_b |" in md
    assert "| gap_closure | 0.41 | -0.1 |" in md
    assert "| probe.identity | 0.95 |  |" in md  # missing in run_b
    assert "| steps |  | 4000 |" in md
    assert "| ci[2] | 0.5 |  |" in md
    assert "curve" not in md and "| ok |" not in md and "| name |" not in md  # series, bools, strings
    assert "| variant | share |\n|---|---|\n| vision | 0.61 |" in md  # included verbatim
    link = md.split("![figures/credit.png](")[1].split(")")[0]
    assert (out.parent / link).resolve() == (study / "seed1" / "run_b" / "figures" / "credit.png").resolve()
    html = out.with_suffix(".html").read_text()
    png = (study / "seed1" / "run_b" / "figures" / "credit.png").read_bytes()
    assert base64.b64encode(png).decode() in html  # embedded: the HTML stands alone
    assert "<th>variant</th>" in html and "<td>0.61</td>" in html and "<td>-0.1</td>" in html


def test_report_searches_a_study_recursively_and_skips_its_own_output(tmp_path):
    study = _runs(tmp_path)
    out = study / "report.md"
    assert main(["report", str(study), "--out", str(out)]) == 0
    assert main(["report", str(study), "--out", str(out)]) == 0  # the second run must not ingest the first
    runs = collect([study], exclude=[out, out.with_suffix(".html")])
    assert [r.name for r in runs] == ["study/seed0/run_a", "study/seed1/run_b"]
    assert [t.name for t in runs[0].tables] == ["table.md"] and runs[1].tables == []
    assert out.read_text().count("| gap_closure |") == 1


def test_report_errors_name_the_file(tmp_path, capsys):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "results.json").write_text("{not json")
    with pytest.raises(UserError, match="results.json: not valid JSON"):
        collect([bad])
    (bad / "results.json").write_text("[1, 2]")
    with pytest.raises(UserError, match="expected a JSON object"):
        collect([bad])
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["report", str(empty), "--out", str(tmp_path / "r.md")]) == 2
    assert "no results.json" in capsys.readouterr().err
    with pytest.raises(UserError, match="not a folder"):
        collect([tmp_path / "missing"])
