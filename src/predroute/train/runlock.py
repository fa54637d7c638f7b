"""What keeps a run folder trustworthy while it trains (issue 18): one trainer at a time, finite steps.

- `hold_run(run, env)`: an exclusive lock (`fcntl.flock` on RUN/.lock, released by the kernel when the
  process ends, however it ends) taken for the whole run; a second process that tries to train the
  same folder gets a one-line refusal naming the holder (process id, host, start time). Under DDP rank 0
  holds it for the group. A folder the run created and that holds nothing but the lock when the run
  fails (bad data, a model that cannot be built) is removed again, so the corrected command starts clean.
- `check_finite(step, loss, model)`: between the backward and the optimizer step, so a NaN or inf loss
  or gradient stops the run naming the step before it reaches the weights or any checkpoint.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import torch

from predroute.errors import UserError

LOCK = ".lock"


@contextlib.contextmanager
def hold_run(run: Path, env=None) -> Iterator[None]:
    """Hold `run`'s lock (rank 0 of `env`; every rank learns whether it was taken) for the block."""
    from predroute.train.dist import broadcast

    main = env is None or env.is_main
    run = Path(run)
    created = not run.exists()
    handle, refusal = None, None
    if main:
        try:
            handle = _acquire(run)
        except UserError as err:
            refusal = str(err)
    if env is not None:
        refusal = broadcast(refusal, env)
    if refusal is not None:
        raise UserError(refusal)
    try:
        yield
    except BaseException:
        if main and created:
            _remove_if_only_lock(run)
        raise
    finally:
        if handle is not None:
            handle.close()  # closing the file releases the flock


def _acquire(run: Path):
    try:
        run.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UserError(f"{run}: is a file; expected a run folder") from None
    handle = open(run / LOCK, "a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "another process"
        handle.close()
        raise UserError(f"{run}: already being trained by {holder}; wait for it to end or choose another --out") from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"process {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
    handle.flush()
    return handle


def _remove_if_only_lock(run: Path) -> None:
    """Undo the folder a failed start created (it holds only the lock, and metrics nobody wrote)."""
    if {p.name for p in run.iterdir()} <= {LOCK}:
        (run / LOCK).unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            run.rmdir()


def check_finite(step: int, loss: torch.Tensor, model: torch.nn.Module) -> None:
    """UserError naming `step` (1-based) when the loss or any gradient is NaN or infinite."""
    if not bool(torch.isfinite(loss.detach()).all()):
        raise UserError(_non_finite(step, f"loss {float(loss.detach()):g}"))
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    if grads:
        peak = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, float("inf"))), float("inf"))
        if not bool(torch.isfinite(peak)):
            raise UserError(_non_finite(step, f"gradient (largest entry {float(peak):g})"))


def _non_finite(step: int, what: str) -> str:
    return (f"step {step}: non-finite {what}; stopped before the optimizer step, so no weights or checkpoint "
            "hold it: train again with a lower --lr into a new --out (this folder's config keeps its lr), "
            "or check the data")
