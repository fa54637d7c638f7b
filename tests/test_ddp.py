"""DDP: the training loop under torchrun with 2 gloo processes on the CPU matches one process on the
same global batch (issue 3, "What it must show")."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess

import pytest
import torch
from safetensors.torch import load_file

from predroute.train.launch import prepare_runs, worker_command
from predroute.train.loop import train
from predroute.train.presets import get_preset

# Tolerance. Both runs see the same global batch of 8 clips and start from the same weights; the only
# difference is arithmetic order: DDP averages two 4-clip mean gradients with a gloo all-reduce where
# one process takes one 8-clip mean (and 4- vs 8-row matmuls block their sums differently). That is
# float32 rounding, a relative gradient error of ~1e-6. AdamW normalises each update to about lr in
# size, so a relative gradient error eps moves a weight by ~lr * eps per step, except for a gradient
# component near zero, where the ratio m / sqrt(v) is itself ill-conditioned and can move by up to
# ~lr. Over 3 steps at lr <= 1e-3 the weights must therefore agree to ~3e-3 at the very worst, and
# in practice (measured here: max |diff| 2e-7) far closer; 1e-4 leaves room for the worst
# conditioned coordinate yet is 10x below the ~1e-3 change that one step on a *different* batch
# (e.g. ranks that do not share the global batch, or that skip the gradient all-reduce) makes.
ATOL = 1e-4
LOSS_RTOL = 1e-4  # the logged global-batch losses: mean of per-rank means vs one mean, rounding only


@pytest.mark.parametrize("readout_route", ["native", "shuffle"])
def test_two_gloo_ranks_match_one_process(tmp_path, monkeypatch, readout_route):
    """With the shuffled route too: each rank must use its own block of the global batch's permutations."""
    monkeypatch.setenv("PREDROUTE_CACHE", str(tmp_path / "cache"))
    cfg = dataclasses.replace(get_preset("smoke"), steps=3, batch_size=8, log_every=1, checkpoint_every=2)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, readout_route=readout_route))
    single = train(cfg, tmp_path / "single")  # also generates the cached data the ranks read
    (run,) = prepare_runs([cfg], [tmp_path / "ddp"])
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run(worker_command(run, nproc=2), env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    a = load_file(str(single / "final" / "model.safetensors"))
    b = load_file(str(run / "final" / "model.safetensors"))
    assert a.keys() == b.keys()
    start = load_file(str(run / "checkpoints" / "step_0000002" / "model.safetensors"))
    moved = max((b[k] - start[k]).abs().max().item() for k in b)
    assert moved > 10 * ATOL  # the last step moved the weights far more than the tolerance
    worst = max((a[k] - b[k]).abs().max().item() for k in a)
    assert worst <= ATOL, worst
    log = lambda r: [json.loads(x) for x in (r / "metrics.jsonl").read_text().splitlines()]
    la, lb = log(single), log(run)
    assert [m["step"] for m in lb] == [1, 2, 3]
    assert all(m["local_batch"] == 4 for m in lb) and all(m["local_batch"] == 8 for m in la)
    for x, y in zip(la, lb, strict=True):
        assert abs(x["loss"] - y["loss"]) <= LOSS_RTOL * abs(x["loss"])
    state = lambda r: torch.load(r / "checkpoints" / "step_0000002" / "state.pt", weights_only=False)
    assert state(run)["sampler"] == state(single)["sampler"]  # rank 0's checkpoint resumes every rank
