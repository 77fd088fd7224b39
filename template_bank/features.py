"""The optional ``/features`` group: per-template feature maps written by the matcher.

``maps`` is float16 (default) or float32, layout (N, C, Hf, Wf) (channels first, as torch), and
``masks`` uint8 (N, Hf, Wf) is the template mask mapped to the feature grid by the extractor's rule
(recorded in the ``mask_rule`` attribute). The group is keyed by ``checkpoint_sha256`` so that
features computed by another checkpoint are detected as stale. Rows are written in blocks and
committed by ``rows_committed``; ``complete`` is written last, so an interrupted feature pass can
be resumed and never reads as finished.
"""

from __future__ import annotations

import os
import shutil
import stat
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import h5py
import numpy as np

from . import schema
from .exceptions import BankError
from .h5util import attr_str, check_space, open_h5
from .header import check_header
from .lock import WriterLock

if TYPE_CHECKING:
    from .reader import Bank


@dataclass
class FeatureSet:
    """Read view of a bank's ``/features`` group."""

    bank: Bank
    extractor: str
    checkpoint_sha256: str
    mask_rule: str
    complete: bool
    shape: tuple  # (N, C, Hf, Wf)
    dtype: str

    @classmethod
    def from_bank(cls, bank: Bank) -> FeatureSet:
        group = bank.h5()["features"]
        return cls(bank, attr_str(group, "extractor", ""), attr_str(group, "checkpoint_sha256", ""),
                   attr_str(group, "mask_rule", ""), bool(group.attrs.get("complete", False)),
                   tuple(group["maps"].shape), str(group["maps"].dtype))

    def maps(self, index=slice(None)) -> np.ndarray:
        return self.bank.h5()["features"]["maps"][index]

    def masks(self, index=slice(None)) -> np.ndarray:
        return self.bank.h5()["features"]["masks"][index]

    def require(self, checkpoint_sha256: str) -> None:
        """Raise unless the features are complete and come from ``checkpoint_sha256``."""
        if not self.complete:
            raise BankError(f"{self.bank.path}: /features is incomplete (an interrupted run); "
                            f"recompute them with `python -m matcher.index`")
        if self.checkpoint_sha256 != checkpoint_sha256:
            raise BankError(f"{self.bank.path}: /features were computed by checkpoint "
                            f"{self.checkpoint_sha256[:12]} ({self.extractor}), not by "
                            f"{checkpoint_sha256[:12]}: recompute them with `python -m "
                            f"matcher.index`")


def check_writable(path: str | os.PathLike) -> None:
    """Features are written into the bank itself: a bank made read-only (no owner write bit,
    or not writable by this process) is refused, naming it, rather than its mode changed or
    the write failing as an unreadable file. The owner bit counts even for root, who could
    write it: it says the bank is not to be changed."""
    real = Path(path).resolve()
    if os.access(real, os.W_OK) and real.stat().st_mode & stat.S_IWUSR:
        return
    link = f" (a link to {real})" if Path(path).is_symlink() else ""
    raise BankError(f"{path}{link}: read-only: chmod u+w it or index a copy")


def drop_features(path: str | os.PathLike, holder: str = "dropping /features") -> None:
    """Replace the bank ``path`` by a copy without ``/features``, under the bank's writer lock
    (``holder`` says who holds it, in the message another writer gets).

    A copy, because HDF5 never gives a deleted group's space back (the file grew by the size
    of the features at every swap). It replaces the file a symlink points to, not the link
    (which would become a private copy, its target keeping the old features), and takes the
    bank's mode (a new file gets the umask's)."""
    check_writable(path)
    real = Path(path).resolve()
    tmp = real.with_name(f"{real.name}.repack")
    lock = WriterLock(path, holder).acquire()
    try:
        with h5py.File(real, "r") as src, h5py.File(tmp, "w") as dst:
            for name in src.attrs:  # keep each attribute's stored type (strings stay strings)
                dst.attrs.create(name, src.attrs[name], dtype=src.attrs.get_id(name).dtype)
            for name in src:
                if name != "features":
                    src.copy(src[name], dst, name=name)
        check_header(tmp)
        shutil.copymode(real, tmp)
        os.replace(tmp, real)
    finally:
        tmp.unlink(missing_ok=True)
        lock.release()


class FeatureWriter:
    """Write ``/features`` into a finished bank, block by block, resumably."""

    def __init__(self, path: str | os.PathLike, *, extractor: str, checkpoint_sha256: str,
                 channels: int, grid: tuple[int, int], mask_rule: str, dtype: str = "float16"):
        if dtype not in schema.FEATURE_DTYPES:
            raise ValueError(f"feature dtype {dtype!r} is not one of {schema.FEATURE_DTYPES}")
        header = check_header(path)
        check_writable(path)
        self.path, self.num_rows = str(path), header.num_rows
        self._lock = WriterLock(path, f"features by {extractor}").acquire()  # see lock.py
        try:
            self._h5 = open_h5(path, "r+")
        except BaseException:
            self._lock.release()
            raise
        group = self._h5.get("features")
        same = (group is not None and attr_str(group, "checkpoint_sha256") == checkpoint_sha256
                and group["maps"].shape[1:] == (channels, *grid)
                and str(group["maps"].dtype) == dtype)
        if group is not None and not same:
            del self._h5["features"]  # stale: another checkpoint or layout
            group = None
        if group is None:
            group = self._h5.create_group("features")
            group.attrs.update({"extractor": extractor, "checkpoint_sha256": checkpoint_sha256,
                                "mask_rule": mask_rule, "complete": False, "rows_committed": 0})
            n, (gh, gw) = self.num_rows, grid
            group.create_dataset("maps", shape=(n, channels, gh, gw), dtype=dtype,
                                 chunks=(1, channels, gh, gw), compression="gzip",
                                 compression_opts=schema.DEFAULT_GZIP_LEVEL, shuffle=True)
            # uncompressed: a block of rows shares a chunk with committed rows, and a
            # compressed chunk cut short by a SIGKILL made them unreadable (writer.py)
            group.create_dataset("masks", shape=(n, gh, gw), dtype="uint8",
                                 chunks=(min(n, 1024) or 1, gh, gw))
        self._group = group

    @property
    def rows_committed(self) -> int:
        return int(self._group.attrs["rows_committed"])

    def write(self, start: int, maps: np.ndarray, masks: np.ndarray) -> None:
        """Write rows [start, start + len(maps)); blocks must arrive in order."""
        if start != self.rows_committed:
            raise BankError(f"{self.path}: feature rows must be written in order; expected row "
                            f"{self.rows_committed}, got {start}")
        if not np.isfinite(maps).all():
            raise BankError(f"{self.path}: feature maps for rows {start}.. contain NaN or inf")
        stop = start + len(maps)
        check_space(self.path, maps.nbytes + masks.nbytes)  # the bank is written in place
        self._group["maps"][start:stop] = maps
        self._group["masks"][start:stop] = masks
        # in place: `attrs[...] = v` deletes, then recreates it (an interrupt between loses it)
        self._group.attrs.modify("rows_committed", stop)
        self._h5.flush()

    def close(self) -> None:
        done = self.rows_committed
        try:
            if done != self.num_rows:
                raise BankError(f"{self.path}: features written for {done} of {self.num_rows} "
                                f"rows")
            self._group.attrs["created_utc"] = datetime.now(UTC).isoformat(timespec="seconds")
            self._group.attrs["complete"] = True
        finally:
            self._h5.close()
            self._lock.release()


def check_features_group(group: h5py.Group, path: str, n: int) -> list[str]:
    """Contract checks of ``/features`` (used by the validator)."""
    where = f"{path}: /features"
    problems = []
    for name in ("extractor", "checkpoint_sha256", "mask_rule", "complete", "rows_committed"):
        if name not in group.attrs:
            problems.append(f"{where}: attribute {name!r} is missing")
    if "maps" not in group or "masks" not in group:
        return problems + [f"{where}: datasets 'maps' and 'masks' are required"]
    maps, masks = group["maps"], group["masks"]
    if str(maps.dtype) not in schema.FEATURE_DTYPES:
        problems.append(f"{where}/maps: dtype {maps.dtype}, expected one of "
                        f"{schema.FEATURE_DTYPES}")
    if maps.ndim != 4 or maps.shape[0] != n:
        problems.append(f"{where}/maps: shape {maps.shape}, expected ({n}, C, Hf, Wf)")
    elif masks.shape != (n, *maps.shape[2:]) or masks.dtype != np.uint8:
        problems.append(f"{where}/masks: shape {masks.shape} {masks.dtype}, expected "
                        f"{(n, *maps.shape[2:])} uint8")
    return problems


def save_features(path: str | os.PathLike, maps: np.ndarray, masks: np.ndarray, *,
                  extractor: str, checkpoint_sha256: str, mask_rule: str,
                  dtype: str = "float16") -> None:
    """Write all features at once (pair of ``load_features``)."""
    writer = FeatureWriter(path, extractor=extractor, checkpoint_sha256=checkpoint_sha256,
                           channels=maps.shape[1], grid=maps.shape[2:], mask_rule=mask_rule,
                           dtype=dtype)
    writer.write(0, maps.astype(dtype), masks.astype(np.uint8))
    writer.close()
