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
from pathlib import Path

import h5py
import numpy as np

from .exceptions import BankError, NotABankError
from .features import FeatureSet
from .h5util import attr_str, open_h5, read_json
from .header import Header, check_header, read_header  # noqa: F401 (the header API)
from .objects import ObjectInfo, read_objects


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
        h5 = self.h5()
        self.objects, self._row_start, self._row_count = self._tables(h5)
        self.fields = tuple(h5[self.kind].keys())
        self.producer = attr_str(h5, "producer", "")
        self.created_utc = attr_str(h5, "created_utc", "")
        self.depth_scale_mm = (float(h5[self.kind]["depth"].attrs["depth_scale_mm"])
                               if "depth" in self.fields else None)

    def _tables(self, h5: h5py.File):
        """The objects table and /meta; a damaged one is a BankError naming the file and the
        dataset (``info`` printed a JSONDecodeError traceback, eval did not name the bank)."""
        where = "/objects"
        try:
            tables = read_objects(h5["objects"])
            where = "/meta/config"
            self.config = read_json(h5["meta"], "config")
            where = "/meta/versions"
            self.versions = read_json(h5["meta"], "versions")
        except (KeyError, ValueError, TypeError) as err:
            self.close()
            raise NotABankError(f"{self.path}: {where} is unreadable or not valid ("
                                f"{type(err).__name__}: {err}); run python -m template_bank "
                                f"validate {self.path}") from None
        return tables

    # ------------------------------------------------------------ handle per process
    def h5(self) -> h5py.File:
        """The open HDF5 file of this process (reopened after a fork), read-only."""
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
        dataset = self.h5()[self.kind][name]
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
        return FeatureSet.from_bank(self) if "features" in self.h5() else None


def load_bank(path: str | os.PathLike) -> Bank:
    """Open a finished bank for reading (pair of ``save_bank``)."""
    return Bank(path)


def load_features(path: str | os.PathLike, checkpoint_sha256: str | None = None):
    """(maps, masks) of a bank; checks the checkpoint key when given."""
    with Bank(path) as bank:
        feats = bank.features
        if feats is None:
            raise BankError(f"{path}: has no /features group")
        if checkpoint_sha256 is not None:
            feats.require(checkpoint_sha256)
        elif not feats.complete:
            raise BankError(f"{path}: /features is incomplete")
        return feats.maps(), feats.masks()
