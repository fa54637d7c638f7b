"""Where a policy's special tokens look: the instrument check behind Table D.3's special-token rows.

For each prefix block, the attention of special token k (head mean) over the main-camera patches is
split into the share that lands in patch k's region of the 4x4 grid (chance 1/16 when it is spread
evenly over the patches) and on patch k itself (chance 1/N): `policy_audit.special_attention`, which
reads the probabilities the policy's own `run_special` computes. An M = N route that addresses its
patch, as anchored indices are meant to make it, shows shares well above chance; the credit share of
Table D.3 can only leave chance if the attention does. Frames: the unperturbed rows of a study's probe
bank (`OUT/diagnostics/bank*.npz`). One thread.

    python benchmarks/special_attention.py runs/rq3/diagnostics/bank_centring.npz \\
        runs/rq3/runs/special_full_seed0 runs/rq3/runs/anchored_full_seed0 [--frames 256]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from predroute.diagnostics.policy_audit import load_bank, special_attention


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bank", help="a study's probe bank (OUT/diagnostics/bank*.npz)")
    parser.add_argument("runs", nargs="+", help="M = N policy run directories")
    parser.add_argument("--frames", type=int, default=256, help="unperturbed bank frames (default 256)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    bank = load_bank(args.bank)
    rows = np.nonzero(bank.condition == "none")[0][:args.frames]
    if not len(rows):
        raise SystemExit(f"{args.bank}: no unperturbed (condition 'none') frames")
    print(f"{len(rows)} unperturbed frames; chance: same region 1/16 = 0.0625, own patch 1/N")
    print("| run | block | same-region share | own-patch share | attention on main patches |")
    print("|---|---:|---:|---:|---:|")
    for run in args.runs:
        shares = special_attention(run, bank, rows)
        for layer in range(len(shares["same_region"])):
            print(f"| {run} | L{layer + 1} | {shares['same_region'][layer]:.3f} | {shares['own_patch'][layer]:.3f} "
                  f"| {shares['on_main'][layer]:.3f} |")


if __name__ == "__main__":
    main()
