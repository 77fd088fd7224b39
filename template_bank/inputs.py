"""An output is never one of the command's own inputs, and goes where it can be written.

``--overwrite --out models/models_info.json`` (or the ``--config`` file, a frame, the target
list) would replace an input with the output, and the input is gone. Every command that takes an
``--out`` lists what it reads, as (what, path) pairs, and calls :func:`refuse_input_out` before
it writes anything. A folder among the inputs stands for everything in it (a scene folder whose
frames are read). Paths are compared after resolving links, and by inode where both exist, so a
symlink or a hard link to an input is caught too.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

Inputs = Iterable[tuple[str, "str | os.PathLike | None"]]


def _same(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist: then they are not the same file
        return False


def _inside(path: Path, folder: Path) -> bool:
    return folder.is_dir() and path.resolve().is_relative_to(folder.resolve())


def input_at(out: str | os.PathLike, inputs: Inputs) -> str | None:
    """How to name the input that ``out`` is, or lies in (a folder input); None if none.

    ``inputs``: (what, path) pairs, e.g. ``("--targets", "lm/test_targets_bop19.json")``;
    a path of None (an option not given) is skipped."""
    out = Path(out)
    for what, path in inputs:
        if path is None:
            continue
        named = what if str(path) in what else f"{what} ({path})"
        if _same(out, Path(path)):
            return named
        if _inside(out, Path(path)):
            return f"{named} (it lies in that folder)"
    return None


def refuse_input_out(out: str | os.PathLike, inputs: Inputs, error: type[Exception],
                     flag: str = "--out") -> None:
    """Raise ``error`` (the command's bad-input error: exit 2) when ``out`` is an input."""
    where = input_at(out, inputs)
    if where is not None:
        raise error(f"{flag} {out} is an input of {where}; write to another file (nothing "
                    f"was changed)")


def unwritable(out: str | os.PathLike) -> Path | None:
    """The folder that would hold ``out`` (its nearest existing ancestor) when this process
    cannot write there (a read-only mount, permissions), else None: asked before any work, so
    the message names the folder instead of a traceback from the first write."""
    folder = Path(out).absolute().parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return None if os.access(folder, os.W_OK) else folder
