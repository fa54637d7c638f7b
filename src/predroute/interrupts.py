"""Ctrl-C that always stops a command (issue 18): a SIGINT handler that remembers the interrupt.

Python's default handler raises KeyboardInterrupt wherever the main thread happens to be; when that
is inside a finalizer or a weakref callback (h5py closes its objects from those), the exception is
printed as "Exception ignored in: ..." and lost, and the command runs on. `installed()` replaces the
handler with one that also sets a flag, and long loops call `check()` at safe points (each episode,
each training step, before an output is renamed into place), so an interrupt lost once is raised at
the next of them; `predroute.cli` turns it into `predroute: interrupted` and exit status 130. The
"Exception ignored" report of such a lost interrupt is silenced (`sys.unraisablehook`): it is not
lost any more, and the user sees one line, not a traceback.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator

_interrupted = False


def _handler(signum, frame) -> None:
    global _interrupted
    _interrupted = True
    raise KeyboardInterrupt


@contextlib.contextmanager
def installed() -> Iterator[None]:
    """Use the remembering SIGINT handler (and silence the reports of swallowed interrupts) for the
    block, from a clean flag; the previous handler and hook come back afterwards. Off the main thread,
    where signals cannot be handled, the block runs unchanged."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    reset()
    handler, hook = signal.signal(signal.SIGINT, _handler), sys.unraisablehook
    sys.unraisablehook = _unraisable(hook)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, handler)
        sys.unraisablehook = hook
        reset()  # outside the block a library caller's own Ctrl-C handling applies


def _unraisable(previous):
    def hook(info) -> None:
        """Drop the report of an interrupt raised inside a finalizer (the flag keeps it); pass on the rest."""
        if _interrupted and info.exc_type is KeyboardInterrupt:
            return
        previous(info)

    return hook


def interrupted() -> bool:
    """Whether a SIGINT arrived inside the current `installed()` block."""
    return _interrupted


def check() -> None:
    """Raise KeyboardInterrupt when a SIGINT arrived, even one a finalizer swallowed."""
    if _interrupted:
        raise KeyboardInterrupt


def reset() -> None:
    global _interrupted
    _interrupted = False
