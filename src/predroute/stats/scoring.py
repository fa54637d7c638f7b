"""Un-blinding and scoring of the real-robot trials (Appendix E.2, Table E.3).

The primary outcome is task success averaged within each block; intervals resample blocks (one
paired bootstrap: every policy sees the same resampled blocks); pairwise comparisons use the exact
two-sided sign test over blocks where the two policies' block scores differ; stage columns count
how often each intermediate stage was reached, to localise failures.

TRIALS.csv columns (header row required, one row per run):
  block, slot, trial   which run (as on the sheet; trial counts from 1)
  success              1 or 0 (also true/false, yes/no)
  stage_<name>         optional: 1/0 per intermediate stage, blank where it does not apply
  run, noise_seed      optional: checked against the key when present
  any other column     ignored (e.g. notes)
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from itertools import combinations
from pathlib import Path

import numpy as np

from predroute.errors import UserError
from predroute.io import read_json, read_text
from predroute.stats.bootstrap import block_bootstrap_ci
from predroute.stats.protocol import KEY_FORMAT, checked_csv, row_cells
from predroute.stats.significance import sign_test

TRIAL_COLUMNS = ("block", "slot", "trial", "success")
_TRUE, _FALSE = ("1", "true", "yes", "1.0"), ("0", "false", "no", "0.0")


@dataclass
class ScoredTrials:
    """Un-blinded trials: success[policy] is (n_blocks, trials) with NaN for runs not logged."""

    key: dict
    success: np.ndarray  # (n_blocks, n_policies, trials) float, NaN = missing
    stages: dict[str, np.ndarray] = field(default_factory=dict)  # name -> same shape, NaN = n/a


def read_key(path: Path) -> dict:
    path = Path(path)
    key = read_json(path, "key file", "written by `predroute protocol sheets` under DIR/key/")
    if key.get("format") != KEY_FORMAT:
        raise UserError(f"{path}: key 'format': expected {KEY_FORMAT!r}; is this a `protocol sheets` key file?")
    for name in ("policies", "trials", "blocks"):
        if name not in key:
            raise UserError(f"{path}: key is missing {name!r}")
    return key


def _parse_bit(value: str, where: str, column: str, blank_ok: bool) -> float:
    v = value.strip().lower()
    if v in _TRUE:
        return 1.0
    if v in _FALSE:
        return 0.0
    if v == "" and blank_ok:
        return float("nan")
    raise UserError(f"{where}, column '{column}': expected 1 or 0{' or blank' if blank_ok else ''}, got {value!r}")


def _locate(cells: dict, key: dict, index: dict, where: str) -> tuple[int, int, int]:
    block = cells["block"]
    if block not in index:
        raise UserError(f"{where}, column 'block': unknown block {block!r} (not in the key)")
    b = index[block]
    slots = key["blocks"][b]["slots"]
    if cells["slot"] not in slots:
        raise UserError(f"{where}, column 'slot': unknown slot {cells['slot']!r} for block {block!r}; expected one of {sorted(slots)}")
    p = key["policies"].index(slots[cells["slot"]])
    try:
        t = int(cells["trial"])
    except ValueError:
        raise UserError(f"{where}, column 'trial': expected an integer 1..{key['trials']}, got {cells['trial']!r}") from None
    if not 1 <= t <= key["trials"]:
        raise UserError(f"{where}, column 'trial': expected 1..{key['trials']}, got {t}")
    seed = cells.get("noise_seed", "")
    if seed and seed != str(key["blocks"][b]["noise_seeds"][t - 1]):
        raise UserError(f"{where}, column 'noise_seed': {seed} does not match the key's seed for trial {t} of block {block!r}")
    return b, p, t - 1


def read_trials(path: Path, key: dict, allow_missing: bool = False) -> ScoredTrials:
    """Read TRIALS.csv and un-blind it with the key; errors name the row and the column."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: trials file not found")
    shape = (len(key["blocks"]), len(key["policies"]), int(key["trials"]))
    success = np.full(shape, np.nan)
    seen: dict[tuple[int, int, int], int] = {}
    index = {blk["block"]: i for i, blk in enumerate(key["blocks"])}
    with io.StringIO(read_text(path, "trials CSV"), newline="") as f:
        reader = checked_csv(f, path, TRIAL_COLUMNS)
        stage_cols = [h for h in reader.fieldnames if h.startswith("stage_")]
        stages = {c[len("stage_"):]: np.full(shape, np.nan) for c in stage_cols}
        for row in reader:
            where, cells = row_cells(reader, row, path)
            if all(cells.get(c, "") == "" for c in TRIAL_COLUMNS):
                continue  # a blank line
            if allow_missing and cells["success"] == "":
                continue  # a run that was not scored
            for col in ("block", "slot", "trial"):
                if cells[col] == "":
                    raise UserError(f"{where}, column '{col}': empty")
            cell = _locate(cells, key, index, where)
            if cell in seen:
                raise UserError(f"{where}, column 'trial': duplicate run (block, slot, trial) first seen on row {seen[cell]}")
            seen[cell] = reader.line_num
            success[cell] = _parse_bit(cells["success"], where, "success", blank_ok=False)
            for name, arr in stages.items():
                arr[cell] = _parse_bit(cells[f"stage_{name}"], where, f"stage_{name}", blank_ok=True)
    _check_complete(success, key, path, allow_missing)
    return ScoredTrials(key=key, success=success, stages=stages)


def _check_complete(success: np.ndarray, key: dict, path: Path, allow_missing: bool) -> None:
    gaps = np.argwhere(np.isnan(success))
    if gaps.size and not allow_missing:
        b, p, t = gaps[0]
        slot = next(s for s, pol in key["blocks"][b]["slots"].items() if pol == key["policies"][p])
        raise UserError(
            f"{path}: {len(gaps)} run(s) missing, first: block {key['blocks'][b]['block']!r}, slot {slot!r}, "
            f"trial {t + 1} (pass --allow-missing to score the blocks that every policy completed)"
        )


def block_scores(scored: ScoredTrials) -> tuple[np.ndarray, np.ndarray]:
    """(n_kept, n_policies) mean success within each block, and the kept block indices.

    A block is kept when every policy has at least one scored run in it, so comparisons stay paired.
    """
    counts = (~np.isnan(scored.success)).sum(axis=2)  # (n_blocks, n_policies)
    kept = np.flatnonzero((counts > 0).all(axis=1))
    if kept.size == 0:
        raise UserError("trials: no block has a scored run for every policy")
    with np.errstate(invalid="ignore"):
        scores = np.nanmean(scored.success[kept], axis=2)
    return scores, kept


def success_table(scored: ScoredTrials, n_boot: int = 10000, seed: int = 0) -> dict[str, dict]:
    """Table E.3 columns: per condition (order of first appearance) and pooled "OOD", success % with
    a 95% paired block-bootstrap interval and the number of blocks:
    {column: {"blocks": n, policy: {"percent", "low", "high"}}}."""
    scores, kept = block_scores(scored)
    blocks = [scored.key["blocks"][i] for i in kept]
    conditions = list(dict.fromkeys(b["condition"] for b in blocks))
    columns = [(c, np.array([b["condition"] == c for b in blocks])) for c in conditions]
    ood = np.array([bool(b["ood"]) for b in blocks])
    if ood.any():
        columns.append(("OOD", ood))
    out = {}
    for name, mask in columns:
        cis = block_bootstrap_ci(scores[mask], n_boot=n_boot, seed=seed)
        out[name] = {"blocks": int(mask.sum())}
        for p, ci in zip(scored.key["policies"], cis, strict=True):
            out[name][p] = {"percent": 100 * ci.estimate, "low": 100 * ci.low, "high": 100 * ci.high}
    return out


def pairwise_sign_tests(scored: ScoredTrials, scope: str = "OOD") -> dict[str, dict]:
    """Exact paired sign test for every pair of policies over the blocks in `scope` ("OOD" or "all"):
    {"A vs B": {"blocks", "wins", "losses", "ties", "p"}}, wins counting blocks where A scored higher."""
    if scope not in ("OOD", "all"):
        raise UserError(f"scope: expected 'OOD' or 'all', got {scope!r}")
    scores, kept = block_scores(scored)
    if scope == "OOD":
        mask = np.array([bool(scored.key["blocks"][i]["ood"]) for i in kept])
    else:
        mask = np.ones(len(kept), bool)
    s, names = scores[mask], scored.key["policies"]
    out = {}
    for i, j in combinations(range(s.shape[1]), 2):
        wins, losses = int((s[:, i] > s[:, j]).sum()), int((s[:, i] < s[:, j]).sum())
        out[f"{names[i]} vs {names[j]}"] = {
            "blocks": int(mask.sum()), "wins": wins, "losses": losses,
            "ties": int(mask.sum()) - wins - losses, "p": sign_test(wins, losses),
        }
    return out


def stage_counts(scored: ScoredTrials) -> dict[str, dict[str, list[int]]]:
    """stage -> policy -> [runs that reached the stage, runs scored for it] (blank cells excluded)."""
    out = {}
    for name, arr in scored.stages.items():
        out[name] = {
            p: [int(np.nansum(arr[:, k] == 1.0)), int((~np.isnan(arr[:, k])).sum())]
            for k, p in enumerate(scored.key["policies"])
        }
    return out
