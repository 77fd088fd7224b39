"""``OUT.partial``: the file a writer fills before it becomes ``OUT`` (``writer.BankWriter``).

What a producer does with it after an interrupt or a failure goes through here, so that no
module outside ``template_bank`` opens a bank file itself: :func:`committed_rows` reads its
commit point, :func:`settle` keeps it for a resume or removes it when nothing was committed.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py

from .lock import live_writer


def partial_path(path: str | os.PathLike) -> Path:
    return Path(f"{path}.partial")


def committed_rows(partial: str | os.PathLike) -> int | None:
    """Rows committed in ``partial`` (``rows_committed`` of its kind's group); 0 when the
    writer was stopped while creating the file, None when it cannot be read."""
    try:
        h5 = h5py.File(partial, "r")
    except OSError:
        return None
    with h5:
        kind = h5.attrs.get("kind")
        kind = kind.decode() if isinstance(kind, bytes) else kind
        group = h5.get(str(kind))
        return int(group.attrs.get("rows_committed", 0)) if group is not None else 0


def settle(out: str | os.PathLike) -> str:
    """After an interrupted or failed writer of ``out``: keep ``OUT.partial`` when it has
    committed rows (a resume continues it), remove it when it has none (nothing to resume),
    never touch one that a live writer holds. Returns what was done, as a sentence."""
    partial = partial_path(out)
    if not partial.exists():
        return "nothing was written"
    if live_writer(out) is not None:
        return f"{partial} belongs to another writer; left alone"
    rows = committed_rows(partial)
    if rows is None:  # unreadable: keep it, a resume decides (it starts over if damaged)
        return f"{partial} kept (unreadable here); --resume continues it or starts over"
    if rows == 0:
        partial.unlink(missing_ok=True)
        return f"no rows were committed; {partial} removed"
    return f"{partial} kept ({rows} rows committed); rerun with --resume to continue"


def file_identity(path: Path) -> tuple[int, int] | None:
    """(device, inode) of ``path``: tells whether the file was replaced under a writer."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino
