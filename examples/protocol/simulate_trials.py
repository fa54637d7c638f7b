"""Simulate a scored trial log for the worked example in docs/protocol.md.

This script plays the robot: it reads the key (which a real evaluator never sees) only to know
which policy ran in each slot, draws success from a fixed per-policy, per-condition rate, and fills
in the blank trials log that `predroute protocol sheets` wrote. The lid stage applies to pot blocks
only and is left blank elsewhere. Deterministic given --seed.

    python examples/protocol/simulate_trials.py --sheets DIR --out TRIALS.csv --seed 0
"""

from __future__ import annotations

import argparse
import csv
import json
import os
from pathlib import Path

import numpy as np

# success probability per policy and condition; lid stage probability on pot blocks
SUCCESS = {
    "baseline": {"id": 0.70, "blur": 0.50, "pot": 0.40},
    "special16": {"id": 0.85, "blur": 0.70, "pot": 0.35},
    "vision": {"id": 0.95, "blur": 0.80, "pot": 0.65},
}
LID = {"baseline": 0.70, "special16": 0.60, "vision": 0.90}


def simulate(sheets: Path, out: Path, seed: int) -> None:
    key = json.loads((sheets / "key" / "key.json").read_text())
    blocks = {b["block"]: b for b in key["blocks"]}
    rng = np.random.default_rng(seed)
    with (sheets / "trials_template.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        block = blocks[row["block"]]
        policy = block["slots"][row["slot"]]
        if block["condition"] == "pot":
            lid = rng.random() < LID[policy]
            # the object can only go into the pot once the lid is off
            ok = lid and rng.random() < SUCCESS[policy]["pot"] / LID[policy]
            row["stage_lid_removed"] = str(int(lid))
        else:
            ok = rng.random() < SUCCESS[policy][block["condition"]]
            row["stage_lid_removed"] = ""
        row["success"] = str(int(ok))
    tmp = out.with_name(f".{out.name}.tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, out)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sheets", type=Path, required=True, help="folder written by `protocol sheets`")
    parser.add_argument("--out", type=Path, required=True, help="scored trials CSV to write")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    simulate(args.sheets, args.out, args.seed)
    print(f"wrote {args.out}")
