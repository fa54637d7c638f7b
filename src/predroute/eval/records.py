"""Per-episode records of a closed-loop evaluation: one JSON line per finished episode (issue 14).

A cell (suite x condition) appends to its own file `records/<suite>__<condition>.jsonl`, one line per
episode as it finishes, so a killed evaluation keeps every finished episode and a resumed one reruns
none of them. A last line cut off by the kill is dropped (and cut from the file before appending).
The records are what the bootstrap intervals and paired comparisons resample.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

from predroute.errors import UserError
from predroute.io import json_safe

FIELDS = ("suite", "task", "condition", "trial", "seed", "success", "steps", "first_success", "instruction")


def cell_path(root: Path, suite: str, condition: str) -> Path:
    """records/<suite>__<condition>.jsonl (':' of a magnitude written as '=')."""
    return Path(root) / "records" / f"{suite}__{condition.replace(':', '=')}.jsonl"


def episode_key(record: dict) -> tuple[str, int, str, int]:
    """(suite, task, condition, trial): what identifies an episode across a resume."""
    return record["suite"], int(record["task"]), record["condition"], int(record["trial"])


def read_records(path: Path, repair: bool = False) -> list[dict]:
    """The records of one cell file ([] if absent). A malformed line anywhere but last is an error; a
    malformed last line (a write cut off by a kill) is dropped, and with `repair` cut from the file."""
    path = Path(path)
    if not path.exists():
        return []
    data = path.read_bytes()
    lines = data.split(b"\n")
    records, good_end, offset = [], 0, 0
    for n, line in enumerate(lines):
        end = offset + len(line) + 1
        if line.strip():
            try:
                rec = json.loads(line)
                missing = [f for f in FIELDS if f not in rec]
                if missing:
                    raise ValueError(f"missing {missing}")
            except ValueError as err:
                if any(rest.strip() for rest in lines[n + 1:]):
                    raise UserError(f"{path}: line {n + 1} is not an episode record ({err})") from None
                break  # the cut-off last line
            records.append(rec)
            good_end = min(end, len(data))
        offset = end
    if repair and good_end < len(data):
        with open(path, "r+b") as f:
            f.truncate(good_end)
    if repair and good_end and not data[:good_end].endswith(b"\n"):  # cut just before its newline
        with open(path, "ab") as f:
            f.write(b"\n")
    return records


def read_all(root: Path) -> list[dict]:
    """Every record under root/records, cells in file-name order, episodes in finishing order."""
    folder = Path(root) / "records"
    if not folder.is_dir():
        return []
    return [r for p in sorted(folder.glob("*.jsonl")) for r in read_records(p)]


class RecordWriter:
    """Appends one record per line to a cell file and flushes it at once (O_APPEND, one write)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        read_records(self.path, repair=True)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)

    def write(self, records: Iterable[dict]) -> None:
        text = "".join(json.dumps(json_safe({f: r[f] for f in FIELDS}), allow_nan=False) + "\n" for r in records)
        if text:
            os.write(self._fd, text.encode())

    def close(self) -> None:
        os.close(self._fd)

    def __enter__(self) -> RecordWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
