"""Ctrl-C (and SIGTERM: scancel, a SLURM time limit) that cannot be lost.

Python raises ``KeyboardInterrupt`` wherever the main thread is when SIGINT arrives; inside a
weakref callback or ``__del__`` (h5py and bpy run many) it is printed as "Exception ignored" and
swallowed, and the job went on to exit 0. The command lines install the handler here, which
also records the request; ``BankWriter.append``, the merge loop and the render loop call
:func:`check`, so the interrupt takes effect there. SIGTERM is handled the same way, so that a
cancelled job also aborts its writer (releasing ``OUT.lock``); the exit code is 128 + the signal.
Without :func:`install` (library use) nothing changes.
"""

from __future__ import annotations

import signal
from contextlib import contextmanager

_requested = 0  # the signal number, 0 when none arrived


def _handler(signum, frame) -> None:
    global _requested
    _requested = signum
    raise KeyboardInterrupt


def install() -> dict:
    """Route SIGINT and SIGTERM through the recording handler (main thread only); returns the
    previous handlers for :func:`restore`."""
    global _requested
    _requested = 0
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


def requested() -> bool:
    return bool(_requested)


def exit_code() -> int:
    """128 + the signal (130 for Ctrl-C, 143 for SIGTERM), as shells report it."""
    return 128 + (_requested or signal.SIGINT)


def check() -> None:
    """Raise ``KeyboardInterrupt`` if Ctrl-C was pressed and swallowed somewhere."""
    if _requested:
        raise KeyboardInterrupt
