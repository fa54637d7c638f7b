"""Checkpoints of a training run: atomic, complete, and enough for a bitwise-exact resume.

A checkpoint is a directory `checkpoints/step_XXXXXXX/` holding
- `model.safetensors`: every tensor of the model's state (online encoder, head, EMA target, buffers);
- `state.pt`: optimizer, LR scheduler and clip-sampler states, the torch / numpy / python RNG states,
  the step count and the training time so far.
Both files are written into a hidden temporary directory that is renamed into place in one
`os.replace`, so a run killed at any moment leaves either a whole checkpoint or none.
"""

from __future__ import annotations

import os
import random
import shutil
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_model, save_model

from predroute.io import atomic_text

CHECKPOINTS = "checkpoints"
FINAL = "final"
WEIGHTS = "model.safetensors"
STATE = "state.pt"


def atomic_write_text(path: Path, text: str) -> None:
    """Write `text` to `path` atomically, flushed to disk before the rename (`predroute.io`)."""
    atomic_text(path, text, fsync=True)


def rng_state() -> dict:
    """The global RNG states that a training step may draw from."""
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _publish(tmp: Path, final: Path) -> None:
    """Rename the finished directory `tmp` to `final` (replacing an older one of the same name)."""
    if final.exists():  # only after a manual edit of the run dir; move it aside so the rename is one step
        trash = final.with_name(f".{final.name}.old-{os.getpid()}")
        os.replace(final, trash)
        os.replace(tmp, final)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp, final)


def _write_weights(model: torch.nn.Module, directory: Path) -> None:
    # save_model (not save_file) de-duplicates tied tensors, which safetensors refuses to store twice
    save_model(model, str(directory / WEIGHTS))
    with open(directory / WEIGHTS, "rb") as f:
        os.fsync(f.fileno())


def save_checkpoint(run_dir: Path, step: int, model: torch.nn.Module, state: dict, keep: int) -> Path:
    """Write checkpoint `step` (weights + `state`) atomically and prune all but the newest `keep`."""
    root = Path(run_dir) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{step:07d}"
    tmp = root / f".{final.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    _write_weights(model, tmp)
    torch.save(state, tmp / STATE)
    _publish(tmp, final)
    for old in list_checkpoints(run_dir)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def list_checkpoints(run_dir: Path) -> list[Path]:
    """Complete checkpoints of a run, oldest first (hidden temporary directories are not listed)."""
    root = Path(run_dir) / CHECKPOINTS
    if not root.is_dir():
        return []
    found = [p for p in root.glob("step_*") if p.is_dir() and (p / WEIGHTS).is_file() and (p / STATE).is_file()]
    return sorted(found, key=lambda p: int(p.name.split("_")[1]))


def clean_partial(run_dir: Path) -> None:
    """Remove temporary directories a killed run left behind."""
    for root in (Path(run_dir) / CHECKPOINTS, Path(run_dir)):
        if root.is_dir():
            for tmp in root.glob(".*.tmp-*"):
                if tmp.is_dir():
                    shutil.rmtree(tmp, ignore_errors=True)
                else:
                    tmp.unlink(missing_ok=True)


def load_checkpoint(path: Path, model: torch.nn.Module) -> dict:
    """Load the weights of checkpoint `path` into `model` and return its `state` dict."""
    load_model(model, str(Path(path) / WEIGHTS), strict=True)
    # weights_only=False: the state holds numpy/python RNG states, and the file is one this loop wrote
    return torch.load(Path(path) / STATE, map_location="cpu", weights_only=False)


def save_final(run_dir: Path, model: torch.nn.Module) -> Path:
    """Write `final/model.safetensors` atomically; returns the weights file."""
    final = Path(run_dir) / FINAL
    tmp = Path(run_dir) / f".{FINAL}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    _write_weights(model, tmp)
    _publish(tmp, final)
    return final / WEIGHTS
