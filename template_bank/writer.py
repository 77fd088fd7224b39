"""Streaming, resumable, atomic writer of template banks and query sets (see ``SCHEMA.md``).

Rows are appended in batches to ``OUT.partial``; ``close()`` validates the whole file, writes the
``complete`` flag last and renames it to ``OUT``. A crash leaves only ``OUT.partial``, whose
``complete`` flag is false, so nothing that was interrupted ever reads as a finished bank.

    with BankWriter("bank.h5", "templates", (224, 224), config=cfg, producer="me 1.0") as w:
        w.add_object(ObjectInfo(6, "cat", 172.0))
        w.append({"rgb": ..., "mask": ..., "depth_mm": ..., ...})   # arrays with axis 0 = row

``mode="resume"`` continues an interrupted ``OUT.partial`` (or a finished ``OUT``), and
``existing()`` tells the producer which rows are already there; ``mode="append"`` adds rows to a
finished bank through a copy, so the original stays valid until the new one is complete.
Every writer holds ``OUT.lock`` (``lock.py``) from construction to close / abort, so two writers
of one output refuse each other instead of silently publishing each other's rows.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
import warnings
from datetime import UTC, datetime
from pathlib import Path

import h5py
import numpy as np

from . import interrupt, schema
from .exceptions import BankError, NotABankError, ValidationError
from .h5util import attr_str, check_space, open_h5, read_json, write_json
from .header import check_header
from .inputs import unwritable
from .lock import WriterLock
from .objects import (
    ObjectInfo,
    contiguous_order,
    object_runs,
    read_objects,
    update_ranges,
    write_objects,
)
from .partial import file_identity, partial_path

MODES = ("create", "resume", "append")
_SMALL_CHUNK = 4096  # rows per chunk for per-row scalars and poses


def library_versions() -> dict:
    from . import __version__

    return {"python": sys.version.split()[0], "numpy": np.__version__, "h5py": h5py.__version__,
            "hdf5": h5py.version.hdf5_version, "template_bank": __version__}


class BankWriter:
    """Write one bank. Arrays follow ``schema.FIELDS``; pass depth as float ``depth_mm``."""

    def __init__(self, path: str | os.PathLike, kind: str, image_size: tuple[int, int], *,
                 config: dict, producer: str, versions: dict | None = None,
                 mode: str = "create", optional_fields: tuple[str, ...] = (),
                 depth_scale_mm: float = schema.DEFAULT_DEPTH_SCALE_MM,
                 gzip_level: int = schema.DEFAULT_GZIP_LEVEL, overwrite: bool = False):
        schema.check_kind(kind)
        if mode not in MODES:
            raise ValueError(f"mode {mode!r} is not one of {MODES}")
        self.path, self.partial = Path(path), partial_path(path)
        self.kind = kind
        self.height, self.width = (int(v) for v in image_size)
        if self.height < 1 or self.width < 1:  # h5py's "chunk dimensions" message said less
            raise ValueError(f"{self.path}: image size {self.height}x{self.width} px: both "
                             f"sides must be at least 1")
        self.config = json.loads(json.dumps(config))  # fails early on non-JSON values
        self.fields = self._select_fields(optional_fields)
        self._gzip = int(gzip_level)
        self._depth_scale = float(depth_scale_mm)
        if not self.path.parent.is_dir():
            raise BankError(f"{self.path}: output folder {self.path.parent} does not exist")
        if unwritable(self.path) is not None:
            raise BankError(f"{self.path}: output folder {self.path.parent} is not writable")
        self._producer, self._versions = str(producer), dict(versions or {})
        self._h5 = None
        self._fresh = False  # True once _create() started a new OUT.partial
        # One writer per output path: taken before OUT.partial is touched (see lock.py).
        self._lock = WriterLock(self.path, f"{kind}, mode {mode}, by {producer}").acquire()
        try:
            self._open(mode, overwrite, producer, versions or {})
        except BaseException:
            self.abort()  # closes what was opened and gives the lock back
            if self._fresh:  # e.g. Ctrl-C while creating it: a half-made file resumes nothing
                self.partial.unlink(missing_ok=True)
            raise
        self._identity = file_identity(self.partial)

    def _open(self, mode: str, overwrite: bool, producer: str, versions: dict) -> None:
        if mode == "create":
            if self.path.exists() and not overwrite:
                raise BankError(f"{self.path}: exists; pass overwrite=True, or mode='resume' / "
                                f"'append' to add to it")
            self._create(producer, versions)
        elif mode == "append" or not self.partial.exists():
            if not self.path.exists():
                if mode == "append":
                    raise BankError(f"{self.path}: cannot append, no such bank")
                self._create(producer, versions)
            else:
                self._start_append()
        else:
            self._resume()

    # ----------------------------------------------------------------- set-up
    def _select_fields(self, optional: tuple[str, ...]) -> list[schema.Field]:
        allowed = {f.name for f in schema.fields_for(self.kind)}
        required = {f.name for f in schema.required_fields(self.kind)}
        for name in optional:
            if name not in allowed:
                raise ValueError(f"optional field {name!r} is not part of a {self.kind} bank; "
                                 f"allowed: {sorted(allowed - required)}")
        return [f for f in schema.FIELDS if f.name in required or f.name in optional]

    def _create(self, producer: str, versions: dict) -> None:
        self.partial.unlink(missing_ok=True)
        self._fresh = True
        self._h5 = h5py.File(self.partial, "w")
        attrs = self._h5.attrs
        attrs["format"] = schema.FORMAT_NAME
        attrs["schema_version"] = schema.SCHEMA_VERSION
        attrs["kind"] = self.kind
        attrs["complete"] = False
        attrs["created_utc"] = datetime.now(UTC).isoformat(timespec="seconds")
        attrs["producer"] = str(producer)
        attrs["image_height"] = self.height
        attrs["image_width"] = self.width
        for key, value in schema.CONVENTIONS.items():
            attrs[key] = value
        meta = self._h5.create_group("meta")
        write_json(meta, "config", self.config)
        write_json(meta, "versions", {**library_versions(), **versions})
        self._h5.create_group("objects")
        group = self._h5.create_group(self.kind)
        group.attrs["rows_committed"] = 0
        for f in self.fields:
            self._create_dataset(group, f)
        self._objects: dict[int, ObjectInfo] = {}
        self._order: list[int] = []  # object ids in row order (rows are contiguous per object)
        self._counts: dict[int, int] = {}
        self._write_objects()

    def _create_dataset(self, group: h5py.Group, f: schema.Field) -> None:
        row = f.row_shape(self.height, self.width)
        # Images: one compressed chunk per row, written once. Per-row scalars and poses share
        # chunks of many rows, so every batch rewrites a chunk that holds committed rows; a
        # compressed chunk is rewritten whole, and a SIGKILL in the middle left it unreadable
        # (resume failed: "filter returned failure during read"). Uncompressed, only the new
        # rows' bytes are written (about 130 B per row in all).
        compressed = dict(compression="gzip", compression_opts=self._gzip, shuffle=True)
        ds = group.create_dataset(f.name, shape=(0, *row), maxshape=(None, *row), dtype=f.dtype,
                                  chunks=(1 if f.is_image else _SMALL_CHUNK, *row),
                                  **(compressed if f.is_image else {}))
        ds.attrs["unit"] = f.unit
        ds.attrs["doc"] = f.doc
        if f.name == "depth":
            ds.attrs["depth_scale_mm"] = self._depth_scale

    def _start_append(self) -> None:
        check_header(self.path)
        shutil.copyfile(self.path, self.partial)
        self._open_existing(self.partial)
        self._h5.attrs["complete"] = False
        self._h5.flush()

    def _resume(self) -> None:
        try:
            self._open_existing(self.partial)
        except (NotABankError, OSError, KeyError) as err:
            warnings.warn(f"{self.partial}: interrupted bank is damaged ({err}); starting over",
                          stacklevel=3)
            self._h5 = None
            self._create(self._producer, self._versions)

    def _open_existing(self, path: Path) -> None:
        self._h5 = open_h5(path, "r+")
        try:
            self._load_existing(path)
        except BaseException:
            self._h5.close()  # a refused resume must not keep the file open
            self._h5 = None
            raise

    def _load_existing(self, path: Path) -> None:
        attrs = self._h5.attrs
        schema.check_version(attr_str(self._h5, "schema_version", "0.0.0"), str(path))
        if attr_str(self._h5, "kind") != self.kind:
            raise BankError(f"{path}: holds {attr_str(self._h5, 'kind')}, not {self.kind}")
        if (int(attrs["image_height"]), int(attrs["image_width"])) != (self.height, self.width):
            raise BankError(f"{path}: image size {attrs['image_height']}x{attrs['image_width']} "
                            f"differs from the requested {self.height}x{self.width}")
        old = read_json(self._h5["meta"], "config")
        if old != self.config:
            diff = sorted(k for k in set(old) | set(self.config)
                          if old.get(k) != self.config.get(k))
            raise BankError(f"{path}: written with another configuration (differs in {diff}); "
                            f"use the same options, or remove the file to start over")
        group = self._h5[self.kind]
        present = {f.name for f in self.fields}
        if set(group.keys()) != present:
            raise BankError(f"{path}: has fields {sorted(group.keys())}, this writer expects "
                            f"{sorted(present)}")
        n = int(group.attrs["rows_committed"])
        for name in group:  # drop rows of a batch that was interrupted before it was committed
            group[name].resize(n, axis=0)
        objects, _, _ = read_objects(self._h5["objects"])
        self._objects = {o.obj_id: o for o in objects}
        # The committed rows, not the table's row ranges, say which rows each object has: the
        # ranges are written after the commit (see append), so an interrupt in between leaves
        # them one batch behind, and a resume that trusted them wrote a bank that fails
        # validation ("/objects row ranges cover 67 rows, the bank has 71").
        try:
            self._order, counts = object_runs(group["obj_id"][:n])
        except ValueError as err:
            raise NotABankError(f"{path}: /{self.kind}/obj_id: {err}") from err
        undeclared = sorted(set(self._order) - set(self._objects))
        if undeclared:
            raise NotABankError(f"{path}: rows of objects {undeclared} that /objects lacks")
        self._counts = dict(zip(self._order, counts, strict=True))
        if "depth" in group:
            self._depth_scale = float(group["depth"].attrs["depth_scale_mm"])

    # ----------------------------------------------------------------- writing
    @property
    def num_rows(self) -> int:
        return int(self._h5[self.kind].attrs["rows_committed"])

    def add_object(self, obj: ObjectInfo) -> None:
        """Declare an object before appending its rows; on resume it must equal the stored one."""
        known = self._objects.get(obj.obj_id)
        if known is not None:
            if not known.same_object(obj):
                raise BankError(f"{self.partial}: object {obj.obj_id} ({obj.name}) differs from "
                                f"the one already in the bank ({known})")
            return
        self._objects[obj.obj_id] = obj
        self._write_objects()

    def set_meta(self, name: str, value) -> None:
        """Store JSON ``value`` as ``/meta/<name>`` (e.g. ``merge_sources``)."""
        if name in ("config", "versions"):
            raise BankError(f"/meta/{name} is written by the writer itself")
        write_json(self._h5["meta"], name, value)

    def existing(self, *names: str) -> dict[str, np.ndarray]:
        """Columns of the rows already committed (e.g. ``existing("obj_id", "view_id")``)."""
        group = self._h5[self.kind]
        return {name: group[name][: self.num_rows] for name in names}

    def append(self, rows: dict[str, np.ndarray]) -> None:
        """Append a batch; every array has the same length along axis 0."""
        interrupt.check()  # a Ctrl-C swallowed by a callback still stops the writer here
        arrays = self._check_batch(rows)
        n = len(arrays["obj_id"])
        if n == 0:
            return
        order = contiguous_order(self._order, arrays["obj_id"], self.partial)
        check_space(self.partial, sum(v.nbytes for v in arrays.values()))  # (uncompressed)
        group = self._h5[self.kind]
        start = self.num_rows
        for name, values in arrays.items():
            group[name].resize(start + n, axis=0)
            group[name][start:start + n] = values
        ids, counts = np.unique(arrays["obj_id"], return_counts=True)
        for obj_id, count in zip(ids.tolist(), counts.tolist(), strict=True):
            self._counts[obj_id] = self._counts.get(obj_id, 0) + count
        # Commit order: (1) the rows, flushed; (2) rows_committed, the one commit point; (3) the
        # /objects row ranges, derived data. A process stopped before (2) leaves the old count
        # (the extra rows are dropped on resume), never a count over rows that were not written;
        # one stopped between (2) and (3) leaves ranges one batch behind, which resume does not
        # read: it derives them from obj_id of the committed rows (_load_existing).
        self._h5.flush()
        # modify() writes in place; `attrs[...] = v` deletes the attribute, then recreates it,
        # and an interrupt in between would lose the count and with it every committed row.
        group.attrs.modify("rows_committed", start + n)
        self._order = order
        self._write_objects()
        self._h5.flush()

    def _check_batch(self, rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        rows = dict(rows)
        if "depth_mm" in rows:
            rows["depth"] = self._quantize_depth(np.asarray(rows.pop("depth_mm")))
        expected = {f.name for f in self.fields}
        if set(rows) != expected:
            missing, extra = sorted(expected - set(rows)), sorted(set(rows) - expected)
            raise BankError(f"{self.partial}: batch fields do not match the bank "
                            f"(missing {missing}, unexpected {extra})")
        n = len(np.asarray(rows["obj_id"]))
        out = {}
        for f in self.fields:
            value = np.asarray(rows[f.name])
            shape = (n, *f.row_shape(self.height, self.width))
            if value.shape != shape:
                raise BankError(f"{self.partial}: {f.name} has shape {value.shape}, expected "
                                f"{shape}")
            if f.dtype == "uint8" and value.dtype != np.uint8:
                raise BankError(f"{self.partial}: {f.name} must be uint8, got {value.dtype}")
            if value.dtype.kind == "f" and not np.isfinite(value).all():
                raise BankError(f"{self.partial}: {f.name} contains NaN or inf "
                                f"(batch rows {np.unique(np.nonzero(~np.isfinite(value))[0])})")
            out[f.name] = value.astype(f.dtype, copy=False)
        unknown = set(np.unique(out["obj_id"]).tolist()) - set(self._objects)
        if unknown:
            raise BankError(f"{self.partial}: rows for undeclared objects {sorted(unknown)}; "
                            f"call add_object() first")
        return out

    def _quantize_depth(self, depth_mm: np.ndarray) -> np.ndarray:
        if not np.isfinite(depth_mm).all():
            raise BankError(f"{self.partial}: depth_mm contains NaN or inf")
        raw = np.rint(depth_mm / self._depth_scale)
        if raw.min(initial=0) < 0 or raw.max(initial=0) > np.iinfo(np.uint16).max:
            raise BankError(f"{self.partial}: depth_mm outside [0, "
                            f"{np.iinfo(np.uint16).max * self._depth_scale:g}] mm for "
                            f"depth_scale_mm={self._depth_scale}")
        return raw.astype(np.uint16)

    def _write_objects(self) -> None:
        order = self._order + [i for i in self._objects if i not in self._order]
        counts = np.array([self._counts.get(i, 0) for i in order], np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        # in place when only the ranges changed (every append): a rewrite deletes the table first
        if not update_ranges(self._h5["objects"], order, starts, counts):
            write_objects(self._h5["objects"], [self._objects[i] for i in order], starts, counts)

    # ----------------------------------------------------------------- finishing
    def close(self) -> Path:
        """Validate, mark complete and rename ``OUT.partial`` to ``OUT``; returns ``OUT``."""
        if self._h5 is None:
            return self.path
        try:
            return self._finish()
        finally:
            self._lock.release()

    def _finish(self) -> Path:
        from .validate import validate_bank

        rows = self.num_rows
        self._objects = {i: self._objects[i] for i in self._order}
        self._write_objects()
        self._h5.close()
        self._h5 = None
        if rows == 0:  # an empty bank is no bank: say so instead of a validator riddle
            self.partial.unlink(missing_ok=True)
            raise BankError(f"{self.path}: closed with no rows written; nothing was saved "
                            f"(and {self.partial.name} was removed)")
        if file_identity(self.partial) != self._identity:
            raise BankError(f"{self.partial}: was removed or replaced while this writer had it "
                            f"open (another writer, or its lock file deleted by hand); "
                            f"{self.path} is not written")
        problems = validate_bank(self.partial, allow_incomplete=True)
        if problems:
            raise ValidationError(str(self.partial), problems)
        with h5py.File(self.partial, "r+") as h5:
            h5.attrs["complete"] = True  # the last write: the bank is finished only now
        os.replace(self.partial, self.path)
        return self.path

    def abort(self, *, discard_empty: bool = False) -> None:
        """Close without finishing; ``OUT.partial`` stays for ``mode='resume'``, unless
        ``discard_empty`` and no row was committed (a refused input: nothing to resume)."""
        empty = discard_empty and self._h5 is not None and self.num_rows == 0
        if self._h5 is not None:
            with contextlib.suppress(OSError, RuntimeError):  # a full disk: close anyway
                self._h5.flush()
            self._h5.close()
            self._h5 = None
        if empty:
            self.partial.unlink(missing_ok=True)  # before the lock is given back
        self._lock.release()

    def __enter__(self) -> BankWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

