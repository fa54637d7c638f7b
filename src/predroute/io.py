"""Writing outputs safely: atomic text, npz and PNG files (temporary file, then rename) and strict JSON."""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np


def umask_bits() -> int:
    """The process umask (mkstemp makes 0600 files; renamed outputs get the usual 0666 & ~umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "", fsync: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside `path` to write to; once the block ends without an error, the
    file gets the usual permissions (0666 & ~umask) and is renamed onto `path` in one step. On an
    error it is removed and `path` is left as it was (a killed run leaves the old file or none).

    `suffix` keeps an extension some writers require (np.savez adds ".npz" otherwise); `fsync`
    flushes the file to disk before the rename (checkpoints)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix + ".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~umask_bits())  # mkstemp makes 0600 files
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_text(path: str | os.PathLike, text: str, fsync: bool = False) -> None:
    """Write UTF-8 text to `path` atomically (`atomic_path`)."""
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_text(text, encoding="utf-8")


def atomic_npz(path: str | os.PathLike, arrays: dict) -> None:
    """np.savez of `arrays` to `path` atomically."""
    with atomic_path(path, suffix=".npz") as tmp, open(tmp, "wb") as f:
        np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})


def json_safe(x):
    """NaN/inf -> None, tensors, numpy scalars and arrays -> Python, tuples -> lists (strict JSON)."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray) or type(x).__name__ == "Tensor":
        return json_safe(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.str_):
        return str(x)
    return x


def save_figure(fig, path: str | os.PathLike, **savefig_kwargs) -> str:
    """Save a matplotlib figure as PNG (dpi 120 unless given) atomically; closes the figure."""
    import matplotlib.pyplot as plt

    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, format="png", **{"dpi": 120, **savefig_kwargs})
    finally:
        plt.close(fig)
    return os.fspath(path)
