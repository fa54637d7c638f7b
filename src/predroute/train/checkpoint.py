"""Checkpoints of a training run: atomic, complete, and enough for a bitwise-exact resume.

A checkpoint is a directory `checkpoints/step_XXXXXXX/` holding
- `model.safetensors`: every tensor of the model's state (online encoder, head, EMA target, buffers);
- `state.pt`: optimizer, LR scheduler and clip-sampler states, the torch / numpy / python RNG states,
  the step count and the training time so far.
Both files are written into a hidden temporary directory that is renamed into place in one
`os.replace` (`predroute.io.atomic_dir`), so a run killed at any moment leaves either a whole
checkpoint or none. A checkpoint that is there but unreadable (a disk that filled up, a file cut
short by hand) is passed over on resume for the previous one (`load_latest`), with a line saying so.
"""

from __future__ import annotations

import random
import shutil
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_model, save_model

from predroute.errors import UserError
from predroute.io import atomic_dir, atomic_text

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


def _write_weights(model: torch.nn.Module, directory: Path) -> None:
    # save_model (not save_file) de-duplicates tied tensors, which safetensors refuses to store twice
    save_model(model, str(directory / WEIGHTS))


def save_checkpoint(run_dir: Path, step: int, model: torch.nn.Module, state: dict, keep: int) -> Path:
    """Write checkpoint `step` (weights + `state`) atomically and prune all but the newest `keep`."""
    final = Path(run_dir) / CHECKPOINTS / f"step_{step:07d}"
    with atomic_dir(final, fsync=True) as tmp:
        _write_weights(model, tmp)
        torch.save(state, tmp / STATE)
    for old in list_checkpoints(run_dir)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def checkpoint_step(path: Path) -> int:
    """The step a checkpoint directory `step_XXXXXXX` holds."""
    return int(Path(path).name.split("_")[1])


def list_checkpoints(run_dir: Path) -> list[Path]:
    """Complete checkpoints of a run, oldest first (hidden temporary directories are not listed)."""
    root = Path(run_dir) / CHECKPOINTS
    if not root.is_dir():
        return []
    found = [p for p in root.glob("step_*") if p.is_dir() and (p / WEIGHTS).is_file() and (p / STATE).is_file()]
    return sorted(found, key=checkpoint_step)


def clean_partial(run_dir: Path) -> None:
    """Remove the temporaries a killed run left in the run directory and its checkpoints folder.

    Called by the process holding the run lock (`predroute.train.runlock`): no other process writes
    there, so every temporary is stale, whichever process made it."""
    for root in (Path(run_dir) / CHECKPOINTS, Path(run_dir)):
        if root.is_dir():
            for tmp in [*root.glob(".*.tmp"), *root.glob(".*.tmp-*")]:
                if tmp.is_dir():
                    shutil.rmtree(tmp, ignore_errors=True)
                else:
                    tmp.unlink(missing_ok=True)


def load_checkpoint(path: Path, model: torch.nn.Module) -> dict:
    """Load the weights of checkpoint `path` into `model` and return its `state` dict."""
    # weights_only=False: the state holds numpy/python RNG states, and the file is one this loop wrote
    state = torch.load(Path(path) / STATE, map_location="cpu", weights_only=False)
    load_model(model, str(Path(path) / WEIGHTS), strict=True)
    return state


def load_latest(checkpoints: list[Path], model: torch.nn.Module) -> tuple[Path, dict] | None:
    """Load the newest readable of `checkpoints` (oldest first) into `model`: (its path, its state),
    or None when there are none. An unreadable one is passed over for the one before, saying so on
    stderr; when none can be read that is a UserError naming them (move them away to start over)."""
    failures = []
    for path in reversed(checkpoints):
        try:
            return path, load_checkpoint(path, model)
        except Exception as err:  # noqa: BLE001 - torch/safetensors raise many kinds on a damaged file
            reason = str(err).strip().splitlines()[0][:160] if str(err).strip() else type(err).__name__
            failures.append(path)
            print(f"predroute: checkpoint {path} is unreadable ({reason}); trying the one before", file=sys.stderr)
    if failures:
        raise UserError(f"{failures[0].parent}: no readable checkpoint ({', '.join(p.name for p in failures)}); "
                        "move the folder away to start the run over")
    return None


def final_weights(run_dir: Path) -> Path:
    """Where a finished run keeps its final weights: `RUN/final/model.safetensors`."""
    return Path(run_dir) / FINAL / WEIGHTS


def save_final(run_dir: Path, model: torch.nn.Module) -> Path:
    """Write `final/model.safetensors` atomically; returns the weights file."""
    with atomic_dir(Path(run_dir) / FINAL, fsync=True) as tmp:
        _write_weights(model, tmp)
    return final_weights(run_dir)
