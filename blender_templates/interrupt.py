"""Ctrl-C that cannot be lost.

Python raises ``KeyboardInterrupt`` wherever the main thread is when SIGINT arrives; inside a
weakref callback or ``__del__`` (h5py and bpy run many) it is printed as "Exception ignored" and
swallowed, and the render went on to exit 0. The handler here also records the request, and the
render loop calls :func:`check` between templates, so the interrupt takes effect there.
"""

from __future__ import annotations

import signal

_requested = False


def _handler(signum, frame) -> None:
    global _requested
    _requested = True
    raise KeyboardInterrupt


def install() -> None:
    """Route SIGINT through the recording handler (main thread only; a no-op elsewhere)."""
    global _requested
    _requested = False
    try:
        signal.signal(signal.SIGINT, _handler)
    except ValueError:  # not the main thread
        pass


def requested() -> bool:
    return _requested


def check() -> None:
    """Raise ``KeyboardInterrupt`` if Ctrl-C was pressed and swallowed somewhere."""
    if _requested:
        raise KeyboardInterrupt
