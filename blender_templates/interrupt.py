"""Ctrl-C / SIGTERM in the render command line: the recording handler of
:mod:`template_bank.interrupt` (re-exported), and what happens to ``OUT.partial`` afterwards."""

from __future__ import annotations

from pathlib import Path

import h5py

from template_bank.interrupt import check, deferred, exit_code, handling, install, requested
from template_bank.lock import live_writer

__all__ = ["after_interrupt", "check", "deferred", "exit_code", "handling", "install", "requested"]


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
