"""Lazy, fork-safe reader of template banks and query sets (see ``SCHEMA.md``).

``Bank(path)`` checks the header (format, schema version, ``complete``) and reads the small
tables; images are read on demand. The HDF5 handle is opened lazily and re-opened in every new
process, so a ``Bank`` can be handed to forked (or spawned) DataLoader workers: each worker gets
its own handle instead of sharing one across ``fork`` (which HDF5 does not support).

Arrays come back exactly as stored (``rgb`` uint8 HxWx3 sRGB RGB; ``mask`` uint8 0/1; poses
float64, mm); ``read("depth_mm", ...)`` returns float32 depth in mm.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from . import schema
from .exceptions import BankError, IncompleteBankError, NotABankError
from .h5util import attr_str, open_h5, read_json
from .objects import ObjectInfo, read_objects


@dataclass(frozen=True)
class Header:
    path: str
    kind: str
    schema_version: str
    complete: bool
    num_rows: int
    image_size: tuple[int, int]  # (height, width)


def read_header(h5: h5py.File, path: str) -> Header:
    """Read and check the root attributes; raises ``NotABankError`` / ``SchemaVersionError``."""
    fmt = attr_str(h5, "format")
    if fmt != schema.FORMAT_NAME:
        raise NotABankError(f"{path}: an HDF5 file but not a template bank (root attribute "
                            f"'format' is {fmt!r}, expected {schema.FORMAT_NAME!r})")
    version = attr_str(h5, "schema_version")
    if version is None:
        raise NotABankError(f"{path}: root attribute 'schema_version' is missing")
    schema.check_version(version, path)
    kind = attr_str(h5, "kind")
    if kind not in schema.KINDS:
        raise NotABankError(f"{path}: root attribute 'kind' is {kind!r}, expected one of "
                            f"{schema.KINDS}")
    if kind not in h5:
        raise NotABankError(f"{path}: group /{kind} is missing")
    try:
        size = (int(h5.attrs["image_height"]), int(h5.attrs["image_width"]))
    except KeyError as err:
        raise NotABankError(f"{path}: root attribute {err} is missing") from err
    complete = bool(h5.attrs["complete"]) if "complete" in h5.attrs else False
    rows = int(h5[kind].attrs.get("rows_committed", -1))
    return Header(str(path), kind, version, complete, rows, size)


def check_header(path: str | os.PathLike, *, allow_incomplete: bool = False) -> Header:
    with open_h5(path) as h5:
        header = read_header(h5, str(path))
    if not header.complete and not allow_incomplete:
        from .lock import live_writer

        flag = "missing" if header.num_rows < 0 else "false"
        writer = live_writer(path)
        if writer is not None:
            raise IncompleteBankError(f"{path}: the 'complete' flag is {flag}: it is still "
                                      f"being written by {writer}")
        raise IncompleteBankError(f"{path}: the 'complete' flag is {flag}: its writer did not "
                                  f"finish (resume the job that wrote it, or rewrite it)")
    return header


class Bank:
    """Read access to one bank. Axis 0 of every per-row array is the row (template) index."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        header = check_header(self.path)
        self.kind = header.kind
        self.schema_version = header.schema_version
        self.image_size = header.image_size
        self._num_rows = header.num_rows
        self._h5: h5py.File | None = None
        self._pid = -1
        h5 = self._file()
        self.objects, self._row_start, self._row_count = read_objects(h5["objects"])
        self.fields = tuple(h5[self.kind].keys())
        self.config = read_json(h5["meta"], "config")
        self.versions = read_json(h5["meta"], "versions")
        self.producer = attr_str(h5, "producer", "")
        self.created_utc = attr_str(h5, "created_utc", "")
        self.depth_scale_mm = (float(h5[self.kind]["depth"].attrs["depth_scale_mm"])
                               if "depth" in self.fields else None)

    # ------------------------------------------------------------ handle per process
    def _file(self) -> h5py.File:
        if self._h5 is None or self._pid != os.getpid():
            # After fork the inherited handle belongs to the parent: never use or close it here.
            self._h5 = open_h5(self.path)
            self._pid = os.getpid()
        return self._h5

    def close(self) -> None:
        if self._h5 is not None and self._pid == os.getpid():
            self._h5.close()
        self._h5 = None

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_h5"], state["_pid"] = None, -1
        return state

    def __enter__(self) -> Bank:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ tables
    def __len__(self) -> int:
        return self._num_rows

    @property
    def object_ids(self) -> list[int]:
        return [o.obj_id for o in self.objects]

    def object(self, obj_id: int) -> ObjectInfo:
        for obj in self.objects:
            if obj.obj_id == int(obj_id):
                return obj
        raise BankError(f"{self.path}: no object {obj_id}; objects are {self.object_ids}")

    def rows_of(self, obj_id: int) -> slice:
        """Row range of one object (rows are contiguous per object)."""
        i = self.object_ids.index(self.object(obj_id).obj_id)
        start = int(self._row_start[i])
        return slice(start, start + int(self._row_count[i]))

    # ------------------------------------------------------------ arrays
    def read(self, name: str, index=slice(None)) -> np.ndarray:
        """Rows ``index`` (int, slice, or any integer array, in any order) of one field."""
        if name == "depth_mm":
            if self.depth_scale_mm is None:
                raise BankError(f"{self.path}: this {self.kind} bank has no depth")
            return self.read("depth", index).astype(np.float32) * np.float32(self.depth_scale_mm)
        if name not in self.fields:
            raise BankError(f"{self.path}: no field {name!r}; fields are {list(self.fields)}")
        dataset = self._file()[self.kind][name]
        if isinstance(index, (int, np.integer, slice)):
            return dataset[index]
        index = np.asarray(index, dtype=np.int64)
        if index.size and (index.min() < 0 or index.max() >= len(self)):
            raise IndexError(f"{self.path}: row index out of range [0, {len(self)})")
        # h5py needs increasing unique indices: read sorted, then restore the caller's order.
        unique, inverse = np.unique(index, return_inverse=True)
        return dataset[unique][inverse.reshape(index.shape)]

    def row(self, i: int) -> dict[str, np.ndarray]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"{self.path}: row {i} out of range [0, {len(self)})")
        return {name: self.read(name, int(i) % len(self)) for name in self.fields}

    __getitem__ = row

    @property
    def features(self):
        """The optional features group as a ``FeatureSet``, or None when absent."""
        from .features import FeatureSet

        return FeatureSet.from_bank(self) if "features" in self._file() else None


def load_bank(path: str | os.PathLike) -> Bank:
    """Open a finished bank for reading (pair of ``save_bank``)."""
    return Bank(path)
