"""Ctrl-C (and SIGTERM: scancel, a SLURM time limit) that cannot be lost.

Python raises ``KeyboardInterrupt`` wherever the main thread is when SIGINT arrives; inside a
weakref callback or ``__del__`` (h5py and bpy run many) it is printed as "Exception ignored" and
swallowed, and the render went on to exit 0. The handler here also records the request, and the
render loop calls :func:`check` between templates, so the interrupt takes effect there.
SIGTERM is handled the same way, so that a cancelled job also aborts its writer (releasing
``OUT.lock``) instead of dying with the lock left behind; the exit code is 128 + the signal.
"""

from __future__ import annotations

import signal

_requested = 0  # the signal number, 0 when none arrived


def _handler(signum, frame) -> None:
    global _requested
    _requested = signum
    raise KeyboardInterrupt


def install() -> None:
    """Route SIGINT and SIGTERM through the recording handler (main thread only)."""
    global _requested
    _requested = 0
    try:
        signal.signal(signal.SIGINT, _handler)
        signal.signal(signal.SIGTERM, _handler)
    except ValueError:  # not the main thread
        pass


def requested() -> bool:
    return bool(_requested)


def exit_code() -> int:
    """128 + the signal (130 for Ctrl-C, 143 for SIGTERM), as shells report it."""
    return 128 + (_requested or signal.SIGINT)


def check() -> None:
    """Raise ``KeyboardInterrupt`` if Ctrl-C was pressed and swallowed somewhere."""
    if _requested:
        raise KeyboardInterrupt
