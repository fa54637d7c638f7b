"""Instrument check of RQ2's backward part (Table C.4): does the stable attention route exist?

Appendix C.3 builds an M = N special-token model under 1-D RoPE whose special token i "attends most
strongly to its corresponding patch in essentially every case"; the backward-only intervention is read
through that route. `table_backward.md`'s "Special i -> patch i" column is the mean over blocks. This
prints it per block, for each trained run and for the same model at initialization (built from the run's
config and seed), on the first 64 validation clips of the run's own data. One thread.

    python benchmarks/attention_route.py runs/rq2/runs/backward/untied-special-token-stream-native-credit_seed0 ...
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

from predroute.data.clips import clip_starts  # noqa: E402
from predroute.diagnostics.probes import gather_frames  # noqa: E402
from predroute.models.forecast import build_model  # noqa: E402
from predroute.studies.rq1 import load_study_data  # noqa: E402
from predroute.studies.rq2 import diagonal_attention_by_block  # noqa: E402
from predroute.train import load_run  # noqa: E402
from predroute.train.data import data_path  # noqa: E402
from predroute.train.loop import load_config, run_config_path  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="finished runs of M = N special-token models")
    ap.add_argument("--clips", type=int, default=64, help="validation clips (the study's diagnostic uses 64)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    frames, data_of = None, None
    print("| run | trained, per block | mean | initialization, per block | mean |")
    print("|---|---|---:|---|---:|")
    for run in args.runs:
        cfg = load_config(run_config_path(run))
        key = (str(data_path(cfg)), cfg.data_size, cfg.horizon)
        if frames is None or data_of != key:
            episodes, val_ids, _ = load_study_data(cfg)
            frames = gather_frames(episodes, clip_starts(episodes, cfg.horizon, val_ids)[:args.clips])
            data_of = key
        cells = []
        for model in (load_run(run), build_model(cfg.model, seed=cfg.seed).eval()):
            blocks = diagonal_attention_by_block(model, frames)
            cells += [" / ".join(f"{v:.3f}" for v in blocks), f"{sum(blocks) / len(blocks):.3f}"]
        print(f"| {run.name} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
