"""Ctrl-C that always stops a command (issue 18): a SIGINT handler that remembers the interrupt.

Python's default handler raises KeyboardInterrupt wherever the main thread happens to be; when that
is inside a finalizer or a weakref callback (h5py closes its objects from those), the exception is
printed as "Exception ignored in: ..." and lost, and the command runs on. `install()` replaces the
handler with one that also sets a flag, and long loops call `check()` at safe points (each episode,
each training step, before an output is renamed into place), so an interrupt lost once is raised at
the next of them; `predroute.cli` turns it into `predroute: interrupted` and exit status 130. The
"Exception ignored" report of such a lost interrupt is silenced (`sys.unraisablehook`): it is not
lost any more, and the user sees one line, not a traceback.
"""

from __future__ import annotations

import signal
import sys
import threading

_interrupted = False


def _handler(signum, frame) -> None:
    global _interrupted
    _interrupted = True
    raise KeyboardInterrupt


def install() -> None:
    """Use the remembering SIGINT handler (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _handler)
        if sys.unraisablehook is not _unraisable:
            _previous.append(sys.unraisablehook)
            sys.unraisablehook = _unraisable


_previous: list = []


def _unraisable(info) -> None:
    """Drop the report of an interrupt raised inside a finalizer (the flag keeps it); pass on the rest."""
    if _interrupted and info.exc_type is KeyboardInterrupt:
        return
    (_previous[-1] if _previous else sys.__unraisablehook__)(info)


def interrupted() -> bool:
    """Whether a SIGINT arrived since `install()` (or the last `reset()`)."""
    return _interrupted


def check() -> None:
    """Raise KeyboardInterrupt when a SIGINT arrived, even one a finalizer swallowed."""
    if _interrupted:
        raise KeyboardInterrupt


def reset() -> None:
    global _interrupted
    _interrupted = False
