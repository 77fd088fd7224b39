"""Small tmpfs mounts for the disk tests (no tests here): a full disk, a read-only folder.

Mounting needs root (CI runs as root); elsewhere the tests that use it are skipped."""

from __future__ import annotations

import contextlib
import subprocess
from pathlib import Path

import pytest


@contextlib.contextmanager
def mounted(path: Path, size: str = "2m", readonly: bool = False):
    """A fresh tmpfs of ``size`` at ``path`` (created), unmounted afterwards."""
    path.mkdir(parents=True, exist_ok=True)
    options = f"size={size}" + (",ro" if readonly else "")
    run = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                         capture_output=True, text=True)
    if run.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({run.stderr.strip() or 'not root'})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def filler(folder: Path, leave_bytes: int = 64 * 1024) -> Path:
    """Fill ``folder``'s file system up to ``leave_bytes`` of free space."""
    import os

    path = folder / "filler"
    st = os.statvfs(folder)
    free = st.f_bavail * st.f_frsize
    path.write_bytes(b"\0" * max(0, free - leave_bytes))
    return path
