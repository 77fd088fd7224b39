"""Ctrl-C (and SIGTERM: scancel, a SLURM time limit) that cannot be lost.

Python raises ``KeyboardInterrupt`` wherever the main thread is when SIGINT arrives; inside a
weakref callback or ``__del__`` (h5py and bpy run many) it is printed as "Exception ignored" and
swallowed, and the job went on to exit 0. The command lines install the handler here, which
also records the request; ``BankWriter.append``, the merge loop and the render loop call
:func:`check`, so the interrupt takes effect there. SIGTERM is handled the same way, so that a
cancelled job also aborts its writer (releasing ``OUT.lock``); the exit code is 128 + the signal
(``template_bank.command`` runs every command line under :func:`handling`). Without
:func:`install` (library use) nothing changes.

Inside :func:`deferred` (around Blender's render and import operators) the handler only records
the signal: a ``KeyboardInterrupt`` raised in a Python callback that Blender's C code called (the
Cycles engine's ``update``) can crash the process (CI saw exit -11 instead of 130), so the
interrupt takes effect when the operator returns, at most one frame later.
"""

from __future__ import annotations

import signal
import sys
from contextlib import contextmanager

_requested = 0  # the signal number, 0 when none arrived
_deferring = 0  # depth of nested deferred() blocks: record only, raise when the block ends


def _handler(signum, frame) -> None:
    global _requested
    _requested = signum
    if not _deferring:
        raise KeyboardInterrupt


def _unraisable(info) -> None:
    """A ``KeyboardInterrupt`` swallowed in a weakref callback or ``__del__`` after our handler
    recorded the signal: not an error (it takes effect at :func:`check`), so no traceback on
    stderr (CI saw one in a run that exited 130 as it should)."""
    if _requested and issubclass(info.exc_type, KeyboardInterrupt):
        return
    _previous_hook(info)


_previous_hook = sys.unraisablehook


def install() -> dict:
    """Route SIGINT and SIGTERM through the recording handler (main thread only); returns the
    previous handlers for :func:`restore`."""
    global _requested, _previous_hook
    _requested = 0
    if sys.unraisablehook is not _unraisable:
        _previous_hook, sys.unraisablehook = sys.unraisablehook, _unraisable
    previous = {}
    try:
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, _handler)
    except ValueError:  # not the main thread
        pass
    return previous


def restore(previous: dict) -> None:
    global _requested
    _requested = 0
    if sys.unraisablehook is _unraisable:
        sys.unraisablehook = _previous_hook
    for signum, handler in previous.items():
        # None: the previous handler was installed from C (Blender's own Python has one), which
        # Python cannot reinstall; ours stays, it only records the signal and interrupts
        if handler is not None:
            signal.signal(signum, handler)


@contextmanager
def handling():
    """The recording handler for the duration of one command (in-process callers, e.g. tests,
    get their own handlers back afterwards)."""
    previous = install()
    try:
        yield
    finally:
        restore(previous)


@contextmanager
def deferred():
    """Record, do not raise, while the block runs (code that calls back into Python from C,
    where an exception can crash it); an interrupt that arrived raises when the block ends."""
    global _deferring
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1
    check()


def requested() -> bool:
    return bool(_requested)


def exit_code() -> int:
    """128 + the signal (130 for Ctrl-C, 143 for SIGTERM), as shells report it."""
    return 128 + (_requested or signal.SIGINT)


def check() -> None:
    """Raise ``KeyboardInterrupt`` if Ctrl-C was pressed and swallowed somewhere."""
    if _requested:
        raise KeyboardInterrupt
