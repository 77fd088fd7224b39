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
from pathlib import Path

import h5py

from template_bank.lock import live_writer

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


def after_interrupt(out: Path) -> str:
    """Keep ``OUT.partial`` when it has committed rows (``--resume`` continues it); remove it
    when it has none (nothing to resume). Never touch one that a live writer holds."""
    partial = Path(f"{out}.partial")
    if not partial.exists():
        return "nothing was written"
    if live_writer(out) is not None:
        return f"{partial} belongs to another writer; left alone"
    rows = _committed_rows(partial)
    if rows is None:
        return f"{partial} kept (unreadable here); --resume continues it or starts over"
    if rows == 0:
        partial.unlink(missing_ok=True)
        return f"no rows were committed; {partial} removed"
    return f"{partial} kept ({rows} rows committed); rerun with --resume to continue"


def _committed_rows(partial: Path) -> int | None:
    try:
        h5 = h5py.File(partial, "r")
    except OSError:
        return None  # unreadable: keep it, --resume decides (it starts over if damaged)
    with h5:
        kind = h5.attrs.get("kind")
        kind = kind.decode() if isinstance(kind, bytes) else kind
        group = h5.get(str(kind))
        # Interrupted while the writer was creating the file: nothing was committed yet.
        return int(group.attrs.get("rows_committed", 0)) if group is not None else 0
