"""Find `results.json` files under run and study folders and what sits beside them.

Generic on purpose: a results.json is any JSON object; its numeric leaves are flattened to dotted
keys; Markdown tables (`*.md`) and figures (`*.png`) in its folder, or in sub-folders that hold no
results.json of their own, belong to it.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from predroute.errors import UserError

MAX_LIST = 16  # longer numeric lists are series (curves), not table entries


@dataclass
class RunResult:
    """One results.json and its companions."""

    name: str  # folder path relative to the argument it was found under
    folder: Path  # the folder holding results.json
    results: dict  # the parsed JSON object
    tables: list[Path] = field(default_factory=list)  # *.md files, included verbatim
    figures: list[Path] = field(default_factory=list)  # *.png files


def flatten(obj, prefix: str = "") -> dict[str, float]:
    """Numeric leaves (not bools) of nested dicts/short lists as {"a.b[0]": value}, in order."""
    out: dict[str, float] = {}
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return out
    if isinstance(obj, (int, float)):
        if isinstance(obj, int) or math.isfinite(obj):
            out[prefix] = obj
        return out
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(obj, list) and len(obj) <= MAX_LIST:
        for i, v in enumerate(obj):
            out.update(flatten(v, f"{prefix}[{i}]"))
    return out


def _load(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise UserError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a JSON object (dict) at the top level, got {type(data).__name__}")
    return data


def _companions(folder: Path, owners: set[Path], exclude: set[Path]) -> tuple[list[Path], list[Path]]:
    tables, figures = [], []
    for root, dirs, files in os.walk(folder):
        root_p = Path(root)
        dirs[:] = sorted(d for d in dirs if (root_p / d).resolve() not in owners)
        for f in sorted(files):
            p = root_p / f
            if p.resolve() in exclude:
                continue
            if f.lower().endswith(".md"):
                tables.append(p)
            elif f.lower().endswith(".png"):
                figures.append(p)
    return tables, figures


def collect(paths: list[Path], exclude: list[Path] | None = None) -> list[RunResult]:
    """Every results.json under `paths` (folders searched recursively, or results.json files)."""
    if not paths:
        raise UserError("paths: expected at least one run or study folder")
    found: list[tuple[Path, Path]] = []
    for p in map(Path, paths):
        if p.is_file() and p.name == "results.json":
            found.append((p, p.parent))
        elif p.is_dir():
            found += [(r, p) for r in sorted(p.rglob("results.json"))]
        else:
            raise UserError(f"{p}: not a folder or a results.json file")
    if not found:
        raise UserError(f"paths: no results.json under {[str(p) for p in paths]}")
    owners = {r.parent.resolve() for r, _ in found}
    skip = {Path(e).resolve() for e in (exclude or [])}
    runs, seen = [], set()
    for res, root in found:
        if res.resolve() in seen:
            continue
        seen.add(res.resolve())
        rel = res.parent.relative_to(root) if res.parent != root else Path()
        name = str(Path(root.resolve().name) / rel) if str(rel) != "." else root.resolve().name
        tables, figures = _companions(res.parent, owners - {res.parent.resolve()}, skip)
        runs.append(RunResult(name, res.parent, _load(res), tables, figures))
    return runs
