"""Where a published number comes from: the source commit and the configs that produced it.

Every `results.json` the studies and the evaluator write carries `provenance(...)`, so a table in
`docs/results/` can be traced to the commit and the full configuration that made it.

The commit is read once per process, at its first request, and kept: a run from a worktree that moves
while it runs records the code it started with, not the code checked out when it writes its file. The
command line asks for it before any command starts (`predroute.cli`), and so does each benchmark.
"""

from __future__ import annotations

import dataclasses
import platform
import subprocess
import sys
from pathlib import Path

_COMMIT: list = []  # the process's first answer, once read


def git_commit() -> str | None:
    """The source tree's commit (with '+dirty' when tracked files have uncommitted changes), None
    outside git; read at this process's first call and the same at every later one."""
    if not _COMMIT:
        _COMMIT.append(_read_commit())
    return _COMMIT[0]


def _read_commit() -> str | None:
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("+dirty" if dirty else "")


def provenance(**configs) -> dict:
    """{"commit", "python", "torch", "configs": {name: config as a dict}}; dataclasses are expanded."""
    try:
        import torch

        torch_version = torch.__version__
    except ImportError:  # pragma: no cover - torch is a dependency
        torch_version = None
    expand = lambda c: dataclasses.asdict(c) if dataclasses.is_dataclass(c) and not isinstance(c, type) else c
    return {"commit": git_commit(), "python": sys.version.split()[0], "platform": platform.platform(),
            "torch": torch_version, "configs": {k: expand(v) for k, v in configs.items()}}
