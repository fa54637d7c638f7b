"""Where a policy's special tokens look: the instrument check behind Table D.3's special-token rows.

For each prefix layer, the attention of special token k (head mean) over the main-camera patches is
split into the share that lands in patch k's region of the 4x4 grid (chance 1/16 when it is spread
evenly over the patches) and on patch k itself (chance 1/N). An M = N route that addresses its
patch, as anchored indices are meant to make it, shows shares well above chance; the credit share of
Table D.3 can only leave chance if the attention does. Frames: the unperturbed rows of a study's probe
bank (`OUT/diagnostics/bank*.npz`). The attention is recomputed explicitly from each layer's
queries and keys, as `VLAPolicy.run_special` computes it through SDPA. One thread.

    python benchmarks/special_attention.py runs/rq3/diagnostics/bank_centring.npz \
        runs/rq3/runs/special_full_seed0 runs/rq3/runs/anchored_full_seed0 [--frames 256]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from predroute.diagnostics.credit import region_index
from predroute.diagnostics.policy_audit import load_bank
from predroute.errors import UserError
from predroute.policies.model import key_mask
from predroute.policies.runner import load_policy


def attention_shares(run: str, bank, rows: np.ndarray, grid: int = 4, batch: int = 64) -> dict:
    """{"same_region", "own_patch", "on_main"}: per-layer lists, means over the frames and special tokens."""
    runner = load_policy(run)
    model = runner.model
    n, m = model.cfg.num_patches, model.cfg.n_special
    if m != n:
        raise UserError(f"{run}: special_attention needs an M = N policy (special_full, anchored_full); "
                        f"this one has {m} special tokens for {n} patches")
    region = region_index(n, grid)  # Table D.3's regions (the credit protocol's)
    same = (region[:, None] == region[None, :]).float()  # (M = N, N)
    tokens = torch.from_numpy(runner.tokenizer.encode([str(s) for s in bank.instructions[rows]]))
    states = torch.from_numpy(runner.state_inputs({"state": bank.states[rows], "state_before": bank.states[rows]}))
    sums = {key: np.zeros(model.cfg.depth) for key in ("same_region", "own_patch", "on_main")}
    with torch.no_grad():
        for start in range(0, len(rows), batch):
            sl = slice(start, start + batch)
            wrist = bank.wrist[rows][sl] if model.cfg.wrist else None
            main, _, _, kv, valid, pos = model._encode(bank.images[rows][sl], tokens[sl], states[sl], wrist)
            xs = model.interface.special(main.shape[0])
            rope = model._rope(pos[1])
            mask = key_mask(torch.cat((valid, valid.new_ones(valid.shape[0], m)), 1))
            for layer, blk in enumerate(model.blocks):
                q, k, v = blk.attn_in(xs, rope)
                keys, values = torch.cat((kv[layer][0], k), 2), torch.cat((kv[layer][1], v), 2)
                p = torch.softmax(q @ keys.transpose(-1, -2) / q.shape[-1] ** 0.5 + mask, dim=-1)
                on_main = p[..., :n].mean(1)  # (B, M, N): head mean over the main patches
                total = on_main.sum(-1)
                sums["same_region"][layer] += ((on_main * same).sum(-1) / total).mean(1).sum().item()
                sums["own_patch"][layer] += (torch.diagonal(on_main, dim1=1, dim2=2) / total).mean(1).sum().item()
                sums["on_main"][layer] += total.mean(1).sum().item()
                xs = blk.attn_out(xs, p @ values)
    return {key: (value / len(rows)).round(4).tolist() for key, value in sums.items()}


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
    n_side = None
    for run in args.runs:
        shares = attention_shares(run, bank, rows)
        if n_side is None:
            n_side = len(shares["same_region"])
            print(f"{len(rows)} unperturbed frames; chance: same region 1/16 = 0.0625, own patch 1/N")
            print("| run | layer | same-region share | own-patch share | attention on main patches |")
            print("|---|---:|---:|---:|---:|")
        for layer in range(len(shares["same_region"])):
            print(f"| {run} | L{layer + 1} | {shares['same_region'][layer]:.3f} | {shares['own_patch'][layer]:.3f} "
                  f"| {shares['on_main'][layer]:.3f} |")


if __name__ == "__main__":
    main()
