"""The header of a bank file (kind, schema version, image size, row count, complete flag)."""

from __future__ import annotations

import os
from dataclasses import dataclass

import h5py

from . import schema
from .exceptions import IncompleteBankError, NotABankError
from .h5util import attr_str, open_h5
from .lock import live_writer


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
        flag = "missing" if header.num_rows < 0 else "false"
        writer = live_writer(path)
        if writer is not None:
            raise IncompleteBankError(f"{path}: the 'complete' flag is {flag}: it is still "
                                      f"being written by {writer}")
        raise IncompleteBankError(f"{path}: the 'complete' flag is {flag}: its writer did not "
                                  f"finish (resume the job that wrote it, or rewrite it)")
    return header
