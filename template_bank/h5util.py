"""Small HDF5 helpers shared by the writer, reader, validator and merger."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import h5py
import numpy as np

from .exceptions import DiskFullError, NotABankError

STR_DTYPE = h5py.string_dtype("utf-8")


def write_str_column(group: h5py.Group, name: str, values: list[str]) -> None:
    group.create_dataset(name, data=np.array(values, dtype=object), dtype=STR_DTYPE)


def read_str_column(dataset: h5py.Dataset) -> list[str]:
    return [v.decode("utf-8") if isinstance(v, bytes) else str(v) for v in dataset[()]]


def write_json(group: h5py.Group, name: str, value) -> None:
    """JSON as a scalar UTF-8 string dataset (attributes are limited to 64 KiB)."""
    if name in group:
        del group[name]
    group.create_dataset(name, data=json.dumps(value, sort_keys=True, indent=1), dtype=STR_DTYPE)


def read_json(group: h5py.Group, name: str):
    raw = group[name][()]
    return json.loads(raw.decode("utf-8") if isinstance(raw, bytes) else raw)


def attr_str(obj: h5py.HLObject, name: str, default: str | None = None) -> str | None:
    if name not in obj.attrs:
        return default
    value = obj.attrs[name]
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def open_h5(path: str | os.PathLike, mode: str = "r") -> h5py.File:
    """Open an HDF5 file with an error that names the file and says what is wrong with it."""
    path = Path(path)
    if mode == "r":
        if not path.exists():
            raise NotABankError(f"{path}: no such file")
        if not path.is_file():
            raise NotABankError(f"{path}: not a regular file")
        if not h5py.is_hdf5(path):
            raise NotABankError(f"{path}: not an HDF5 file (wrong signature; truncated or "
                                f"another format)")
    try:
        return h5py.File(path, mode)
    except OSError as err:
        from .lock import live_writer

        writer = live_writer(path)
        if writer is not None:  # not damaged: HDF5 refused because a live writer has it open
            raise NotABankError(f"{path}: cannot be opened now: it is being written by "
                                f"{writer}; wait for that writer to finish") from err
        raise NotABankError(f"{path}: cannot be opened as HDF5 ({err}); the file is probably "
                            f"truncated or was being written when its writer died") from err


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def row_chunks(n: int, step: int):
    """Yield slices covering range(n) in blocks of ``step`` rows."""
    for start in range(0, n, step):
        yield slice(start, min(n, start + step))


def first_duplicate(keys: np.ndarray) -> tuple[int, int] | None:
    """Indices (a, b) of two rows of ``keys`` ((N, K) numbers) that are equal, None if all rows
    differ: the check of the unique row keys (``schema.ROW_KEYS``) of validate and merge."""
    keys = np.asarray(keys, np.float64).reshape(len(keys), -1)
    order = np.lexsort(keys.T[::-1])
    same = np.all(keys[order][1:] == keys[order][:-1], axis=1)
    if not same.any():
        return None
    i = int(np.nonzero(same)[0][0])
    return tuple(sorted((int(order[i]), int(order[i + 1]))))


SPACE_MARGIN = 1 << 20  # HDF5's own metadata (chunk index, attributes) beside the data


def check_space(path: str | os.PathLike, need: int) -> None:
    """Refuse a write of about ``need`` bytes into ``path`` that its file system cannot take.

    Asked before the write: once HDF5 runs out of space mid-write its file is in a state that
    printed a hundred lines of errors and then crashed the process (rc 139) when closed."""
    folder = Path(path).absolute().parent
    st = os.statvfs(folder)
    free = st.f_bavail * st.f_frsize
    if need + SPACE_MARGIN > free:
        raise DiskFullError(f"{path}: disk full: the next write needs about "
                            f"{(need + SPACE_MARGIN) / 1e6:.1f} MB, {free / 1e6:.1f} MB are "
                            f"free in {folder}")
