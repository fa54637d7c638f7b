"""Writing outputs safely: atomic text, npz and PNG files (temporary file, then rename) and strict JSON."""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np


def umask_bits() -> int:
    """The process umask (mkstemp makes 0600 files; renamed outputs get the usual 0666 & ~umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_text(path: Path, text: str) -> None:
    """Write text to a temporary file beside `path`, then rename (a killed run leaves the old file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.chmod(tmp, 0o666 & ~umask_bits())  # mkstemp makes 0600 files
    os.replace(tmp, path)


def atomic_npz(path: Path, arrays: dict) -> None:
    """np.savez to a temporary file beside `path`, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".npz")
    with os.fdopen(fd, "wb") as f:
        np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})
    os.chmod(tmp, 0o666 & ~umask_bits())
    os.replace(tmp, path)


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


def save_figure(fig, path: str | os.PathLike) -> str:
    """Save a matplotlib figure as PNG through a temporary file and rename; closes the figure."""
    import matplotlib.pyplot as plt

    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=os.path.dirname(path) or ".")
    os.close(fd)
    try:
        fig.savefig(tmp, format="png", dpi=120)
        os.chmod(tmp, 0o666 & ~umask_bits())  # mkstemp makes 0600 files; give the figure normal permissions
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.remove(tmp)
    return path
