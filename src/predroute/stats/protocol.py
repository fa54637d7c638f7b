"""The blind, paired real-robot evaluation protocol (Appendix E.2): blocks, sheets and the key.

Each block fixes one instruction and one staged layout. Every policy runs `trials` trials in the
block with matched flow-matching noise (the same noise seed for every policy in trial t), the
operator sees only an anonymous slot label, and the order of slots is rotated from trial to trial.
The slot -> policy assignment is drawn afresh for every block, so a label seen in one block says
nothing about another, and it is written only to the key file, which the evaluator never sees.

blocks.csv columns (header row required, one row per block):
  block            unique block id (letters, digits, `_`, `-`, `.`); names the sheet file
  condition        evaluation condition, e.g. `id`, `blur`, `pot` (Table E.2)
  instruction      the language instruction given to every policy in the block
  layout_id        id of the staged start layout
  reference_photo  optional: path of the layout's reference photograph (blank = fill in by hand)
  ood              optional: 1 if the condition is out of distribution, 0 if not; when the column is
                   absent or blank, conditions named `id`, `in_distribution`, `in-distribution`,
                   `none` count as in distribution and every other condition as OOD
  task, notes      optional, copied onto the sheet
"""

from __future__ import annotations

import csv
import io
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from predroute.errors import UserError, check_number
from predroute.io import atomic_json, atomic_text, read_text

BLOCK_COLUMNS = ("block", "condition", "instruction", "layout_id")
OPTIONAL_BLOCK_COLUMNS = ("reference_photo", "ood", "task", "notes")
IN_DISTRIBUTION = ("id", "in_distribution", "in-distribution", "none")
# Neutral slot labels: no vowels-first words, no letters A-J that policies are often called by.
SLOT_LABELS = tuple("KLMNPQRSTUVWXYZ")
KEY_FORMAT = "predroute-protocol-key/1"
KEY_WARNING = (
    "DO NOT GIVE THIS FILE TO THE EVALUATOR. It maps anonymous slot labels to policies; "
    "keep it apart from the sheets until every trial is scored."
)
_ID_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


@dataclass(frozen=True)
class Block:
    """One matched evaluation block (a row of blocks.csv)."""

    block: str  # unique id, also the sheet file name
    condition: str  # e.g. "id", "blur", "pot"
    instruction: str  # instruction given to every policy
    layout_id: str  # staged start layout
    ood: bool  # pooled into the OOD column of Table E.3
    reference_photo: str = ""  # path of the reference photograph, "" = to be filled by hand
    task: str = ""  # optional task name
    notes: str = ""  # optional free text for the operator


def _parse_ood(value: str, condition: str, where: str) -> bool:
    value = value.strip().lower()
    if value == "":
        return condition.strip().lower() not in IN_DISTRIBUTION
    if value in ("1", "true", "yes"):
        return True
    if value in ("0", "false", "no"):
        return False
    raise UserError(f"{where}, column 'ood': expected 0 or 1 (or blank), got {value!r}")


def checked_csv(f, path: Path, required) -> csv.DictReader:
    """A DictReader over an open CSV whose (stripped) header must hold the `required` columns."""
    reader = csv.DictReader(f)
    header = [h.strip() for h in (reader.fieldnames or [])]
    missing = [c for c in required if c not in header]
    if missing:
        raise UserError(f"{path}: row 1 (header): missing column(s) {missing}; expected {list(required)}")
    reader.fieldnames = header
    return reader


def row_cells(reader: csv.DictReader, row: dict, path: Path) -> tuple[str, dict]:
    """("FILE: row N", stripped cells) of one data row; a row longer than the header is an error."""
    where = f"{path}: row {reader.line_num}"
    if None in row:
        raise UserError(f"{where}: more fields than the {len(reader.fieldnames)} header columns")
    return where, {k: (v or "").strip() for k, v in row.items()}


def read_blocks(path: Path) -> list[Block]:
    """Parse blocks.csv (columns in the module docstring); errors name the row and column."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: blocks file not found (expected a CSV with columns {', '.join(BLOCK_COLUMNS)})")
    with io.StringIO(read_text(path, "blocks CSV"), newline="") as f:
        reader = checked_csv(f, path, BLOCK_COLUMNS)
        blocks, seen = [], {}
        for row in reader:
            line = reader.line_num
            where, cells = row_cells(reader, row, path)
            for col in BLOCK_COLUMNS:
                if not cells[col]:
                    raise UserError(f"{where}, column '{col}': empty; every block needs a {col}")
            if not _ID_RE.match(cells["block"]):
                raise UserError(f"{where}, column 'block': {cells['block']!r} is not a valid id (letters, digits, _ - .)")
            if cells["block"] in seen:
                raise UserError(f"{where}, column 'block': duplicate block id {cells['block']!r} (first on row {seen[cells['block']]})")
            seen[cells["block"]] = line
            ood = _parse_ood(cells.get("ood", ""), cells["condition"], where)
            extra = {c: cells.get(c, "") for c in ("reference_photo", "task", "notes")}
            blocks.append(Block(cells["block"], cells["condition"], cells["instruction"], cells["layout_id"], ood, **extra))
    if not blocks:
        raise UserError(f"{path}: no blocks (expected one row per block after the header)")
    return blocks


def slot_labels(policies: list[str]) -> tuple[str, ...]:
    """The first k neutral labels; refuses policy names that could be read as a label."""
    if len(policies) < 2:
        raise UserError(f"policies: expected at least 2 policies to compare, got {policies}")
    if len(set(policies)) != len(policies):
        raise UserError(f"policies: duplicate policy name in {policies}")
    if len(policies) > len(SLOT_LABELS):
        raise UserError(f"policies: at most {len(SLOT_LABELS)} policies per block, got {len(policies)}")
    clash = [p for p in policies if p.strip().upper() in SLOT_LABELS]
    if clash:
        raise UserError(f"policies: {clash} would read as an anonymous slot label; rename the policy")
    return SLOT_LABELS[: len(policies)]


def block_plan(policies: list[str], n_blocks: int, trials: int, seed: int) -> list[dict]:
    """Per block: a fresh slot -> policy permutation, the rotated run order and the matched noise seeds.

    Trial t runs the slots in the order rotated by t (every slot goes first equally often when
    trials is a multiple of the number of policies); every slot in trial t gets the same noise seed.
    """
    if trials < 1:
        raise UserError(f"trials: expected at least 1 trial per policy and block, got {trials}")
    labels = slot_labels(policies)
    plan = []
    for b in range(n_blocks):
        rng = np.random.default_rng([seed, b])
        perm = rng.permutation(len(policies))
        noise = rng.integers(0, 2**31 - 1, size=trials)
        order = [[labels[(t + j) % len(labels)] for j in range(len(labels))] for t in range(trials)]
        plan.append(
            {
                "slots": {labels[i]: policies[int(perm[i])] for i in range(len(labels))},
                "order": order,
                "noise_seeds": [int(s) for s in noise],
            }
        )
    return plan


def _sheet_rows(block: Block, plan: dict, stages: list[str]) -> list[dict]:
    rows, run = [], 0
    for t, order in enumerate(plan["order"], start=1):
        for slot in order:
            run += 1
            row = {"block": block.block, "run": run, "trial": t, "slot": slot, "noise_seed": plan["noise_seeds"][t - 1]}
            row.update({"success": ""}, **{f"stage_{s}": "" for s in stages}, notes="")
            rows.append(row)
    return rows


def render_sheet_md(block: Block, plan: dict, stages: list[str]) -> str:
    """One operator sheet: block facts, reference-photo field, and the run table (no policy names)."""
    photo = block.reference_photo or "________________ (attach or name the photograph)"
    head = [
        f"# Evaluation sheet: block {block.block}",
        "",
        f"- Condition: {block.condition}",
        f"- Instruction: \"{block.instruction}\"",
        f"- Layout id: {block.layout_id}",
        f"- Reference photo: {photo}",
    ]
    head += [f"- Task: {block.task}"] if block.task else []
    head += [f"- Notes: {block.notes}"] if block.notes else []
    head += [
        "",
        "Restore the start layout from the reference photo before every run. Run the slots in the",
        "order below, set the noise seed shown for the run, and score success as 1 or 0.",
        "",
    ]
    rows = _sheet_rows(block, plan, stages)
    cols = ["run", "trial", "slot", "noise_seed", "success", *(f"stage_{s}" for s in stages), "notes"]
    table = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    table += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    return "\n".join(head + table) + "\n"


def render_sheet_csv(block: Block, plan: dict, stages: list[str]) -> str:
    rows = _sheet_rows(block, plan, stages)
    buf = io.StringIO()
    meta = csv.writer(buf, lineterminator="\n")
    for key, value in (("condition", block.condition), ("instruction", block.instruction),
                       ("layout_id", block.layout_id), ("reference_photo", block.reference_photo)):
        meta.writerow([f"# {key}", value])
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def trials_template(blocks: list[Block], plans: list[dict], stages: list[str]) -> str:
    """One blank scoring CSV for every run of every block, the input `protocol score` reads."""
    buf = io.StringIO()
    rows = [r for b, p in zip(blocks, plans, strict=True) for r in _sheet_rows(b, p, stages)]
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def build_key(blocks: list[Block], plans: list[dict], policies: list[str], trials: int, seed: int,
              stages: list[str]) -> dict:
    return {
        "warning": KEY_WARNING,
        "format": KEY_FORMAT,
        "policies": list(policies),
        "trials": int(trials),
        "seed": int(seed),
        "stages": list(stages),
        "blocks": [
            {"block": b.block, "condition": b.condition, "ood": b.ood, "instruction": b.instruction,
             "layout_id": b.layout_id, "slots": p["slots"], "noise_seeds": p["noise_seeds"]}
            for b, p in zip(blocks, plans, strict=True)
        ],
    }


def write_sheets(policies: list[str], blocks_csv: Path, trials: int, seed: int, out: Path,
                 fmt: str = "md", stages: list[str] | None = None, force: bool = False) -> dict[str, Path]:
    """Write DIR/sheets/<block>.<fmt>, DIR/trials_template.csv and the key DIR/key/key.json.

    The key of a real evaluation cannot be recreated once trials are logged against it, so an `out`
    that holds one is refused; with `force` the sheets are rewritten only when they belong to that
    same key (same policies, blocks, trials, seed and stages), which is then left untouched, and a
    trials template that was edited (it may hold logged trials) is never replaced (issue 18)."""
    if fmt not in ("md", "csv"):
        raise UserError(f"format: expected 'md' or 'csv', got {fmt!r}")
    check_number("--trials", trials, low=1, integer=True)
    stages = list(stages or [])
    bad = [s for s in stages if not _ID_RE.match(s)]
    if bad:
        raise UserError(f"stages: {bad} are not valid stage names (letters, digits, _ - .)")
    blocks = read_blocks(blocks_csv)
    plans = block_plan(list(policies), len(blocks), trials, seed)
    out = Path(out)
    key = build_key(blocks, plans, list(policies), trials, seed, stages)
    template = trials_template(blocks, plans, stages)
    keep_key = _check_existing(out, key, template, force)
    render = render_sheet_md if fmt == "md" else render_sheet_csv
    for b, p in zip(blocks, plans, strict=True):
        atomic_text(out / "sheets" / f"{b.block}.{fmt}", render(b, p, stages))
    atomic_text(out / "trials_template.csv", template)
    if not keep_key:
        atomic_json(out / "key" / "key.json", key)
        atomic_text(out / "key" / "DO_NOT_SHARE.txt", KEY_WARNING + "\n")
    return {"sheets": out / "sheets", "template": out / "trials_template.csv", "key": out / "key" / "key.json"}


def _check_existing(out: Path, key: dict, template: str, force: bool) -> bool:
    """Whether `out` already holds this very key (kept as it is); refuses every other overwrite."""
    path = out / "key" / "key.json"
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: is a file; expected a folder for the sheets and the key")
    if not path.exists():
        return False
    if not force:
        raise UserError(f"--out {out}: already holds a blind key ({path}), which trials may be logged against; "
                        "choose a new --out (or --force to rewrite the sheets of this same key)")
    try:
        same = json.loads(read_text(path, "key file")) == json.loads(json.dumps(key))
    except json.JSONDecodeError:
        same = False
    if not same:
        raise UserError(f"--out {out}: the key there ({path}) belongs to other policies, blocks, trials, seed or "
                        "stages; --force rewrites only the sheets of the same key: choose a new --out")
    old = out / "trials_template.csv"
    if old.exists() and read_text(old, "trials template") != template:
        raise UserError(f"--out {out}: {old} was edited (it may hold logged trials); move it away first")
    return True
