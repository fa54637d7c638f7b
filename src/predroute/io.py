"""Writing outputs safely: atomic text, npz, PNG files and folders (temporary, then rename), strict JSON.

Temporaries sit beside their target as `.NAME.PID-RANDOM[SUFFIX].tmp`: the writer's process id in the
name lets a later write of the same target (`remove_stale`) find and remove what a killed writer left
(SIGKILL, power loss) without touching one that a live process is still writing. Process ids are
those of this machine: on a folder shared between machines, a temporary of a writer on another host
whose id is not running here would count as stale.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from predroute import interrupts
from predroute.errors import UserError

_TEMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)-[^/]*\.tmp$")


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
    path = _writable_target(path)
    try:
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}-", suffix=suffix + ".tmp")
    except OSError as err:
        raise UserError(f"{path}: cannot write here ({err.strerror})") from None
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~umask_bits())  # mkstemp makes 0600 files
        interrupts.check()  # an interrupt a finalizer swallowed must not publish the output
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, fsync: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside `path` to fill; once the block ends without an error, it is
    renamed onto `path` (an older `path` is moved aside first, so the switch is one rename). On an
    error it is removed and `path` is left as it was. `fsync` flushes every file before the rename."""
    path = _writable_target(path, folder=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}-", suffix=".tmp"))
    os.chmod(tmp, 0o777 & ~umask_bits())  # mkdtemp makes 0700 folders
    try:
        yield tmp
        if fsync:
            for file in tmp.rglob("*"):
                if file.is_file():
                    with open(file, "rb") as f:
                        os.fsync(f.fileno())
        interrupts.check()
        _publish_dir(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _publish_dir(tmp: Path, final: Path) -> None:
    if not final.exists():
        os.replace(tmp, final)
        return
    trash = final.with_name(f".{final.name}.{os.getpid()}-old.tmp")  # removed, or found stale later
    os.replace(final, trash)
    os.replace(tmp, final)
    shutil.rmtree(trash, ignore_errors=True)


def _writable_target(path: str | os.PathLike, folder: bool = False) -> Path:
    """`path` as a Path whose parent folder exists, after removing stale temporaries of it; a target
    that is the wrong kind (a folder where a file goes, or a file where a folder goes) is a UserError."""
    path = Path(path)
    if path.is_dir() != folder and path.exists():
        raise UserError(f"{path}: is {'a file' if folder else 'a folder'}; expected {'a folder' if folder else 'a file'}"
                        " path to write (choose another path or move it away)")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UserError(f"{parent}: is a file, so {path} cannot be written inside it")
            break
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path.parent, path.name)
    return path


def check_writable(path: str | os.PathLike, folder: bool = False) -> Path:
    """Fail early, before any long computation, when `path` cannot be written: a UserError naming it
    (a read-only or full file system, a file where a folder goes). Folders it had to make for the probe
    are removed again when it fails."""
    path = Path(path)
    made = [p for p in [path.parent, *path.parent.parents] if not p.exists()]
    try:
        path = _writable_target(path, folder)
        with tempfile.TemporaryFile(dir=path.parent, prefix=f".{path.name}.{os.getpid()}-probe"):
            pass
    except OSError as err:
        for p in made:  # innermost first
            with contextlib.suppress(OSError):
                p.rmdir()
        raise UserError(f"{path}: cannot write here ({err.strerror})") from None
    return path


def _owner_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_stale(folder: str | os.PathLike, name: str | None = None) -> list[Path]:
    """Remove the temporaries (files or folders) in `folder` whose writing process no longer runs, only
    those of target `name` when given; says so on stderr, one line each, and returns them."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for entry in folder.glob(f".{glob_escape(name)}.*.tmp" if name else ".*.tmp"):
        m = _TEMP.match(entry.name)
        if m is None or (name is not None and m["name"] != name) or _owner_alive(int(m["pid"])):
            continue
        shutil.rmtree(entry, ignore_errors=True) if entry.is_dir() else entry.unlink(missing_ok=True)
        removed.append(entry)
        print(f"predroute: removed {entry}, left by an interrupted run (process {m['pid']})", file=sys.stderr)
    return removed


def glob_escape(name: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", name)


def atomic_text(path: str | os.PathLike, text: str, fsync: bool = False) -> None:
    """Write UTF-8 text to `path` atomically (`atomic_path`)."""
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_text(text, encoding="utf-8")


def atomic_json(path: str | os.PathLike, data, indent: int | None = 2, fsync: bool = False, **dumps_kwargs) -> None:
    """Write `data` as strict JSON (`json_safe`: NaN/inf become null) to `path` atomically."""
    atomic_text(path, strict_json(data, indent=indent, **dumps_kwargs) + "\n", fsync=fsync)


def strict_json(data, **dumps_kwargs) -> str:
    """`json.dumps` of `json_safe(data)` that refuses NaN/inf (standard JSON; Python's default is not)."""
    return json.dumps(json_safe(data), allow_nan=False, **dumps_kwargs)


def read_text(path: str | os.PathLike, what: str = "file") -> str:
    """The UTF-8 text of `path`; a missing, unreadable or non-UTF-8 file is a UserError naming it."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise UserError(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise UserError(f"{path}: is a folder; expected a {what}") from None
    except OSError as err:
        raise UserError(f"{path}: cannot read the {what} ({err.strerror})") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise UserError(f"{path}: not UTF-8 text (byte {err.start}: {data[err.start:err.start + 1]!r}); "
                        f"save the {what} as UTF-8") from None


def read_json(path: str | os.PathLike, what: str = "JSON file", missing: str = "") -> dict:
    """The JSON object in `path`; a missing file (`missing` says where one comes from), non-UTF-8 text,
    invalid JSON or a value that is not an object is a UserError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: {what} not found{f' ({missing})' if missing else ''}")
    try:
        data = json.loads(read_text(path, what))
    except json.JSONDecodeError as err:
        raise UserError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a JSON object (a {what})")
    return data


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


def time_left(seconds: float) -> str:
    """A progress line's estimate: 'about 4 min left', or '44 s left' under a minute."""
    return f"about {seconds / 60:.0f} min left" if round(seconds) >= 60 else f"{max(0.0, seconds):.0f} s left"
