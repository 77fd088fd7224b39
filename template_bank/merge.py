"""Join shards written by parallel renderers into one self-contained bank.

``python -m template_bank merge OUT SHARD...``: rows are physically copied (no virtual datasets,
so the result can be handed on alone) in the order the shards are given; if that would split an
object's rows, rows are stably regrouped by object. ``/meta/merge_sources`` records each source's
file name, sha256, row count and the destination row ranges its rows went to. Duplicate rows
(the same key, ``schema.ROW_KEYS``) within or across shards are refused, as is the same file twice.
Shards that carry a shard plan (``config["shard"]``) must form whole sets of one render
(``shards.py``): a missing shard or shards of different settings are refused unless
``allow_partial``, which prints the problems and records them in the merged config.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from . import interrupt, schema
from .exceptions import BankError
from .h5util import first_duplicate, sha256_file
from .inputs import refuse_input_out
from .reader import Bank
from .shards import check_shard_set
from .writer import BankWriter

BLOCK = 256


def _open_sources(sources: list[Path]) -> list[Bank]:
    if not sources:
        raise BankError("merge: no source banks given")
    banks = [Bank(p) for p in sources]
    first = banks[0]
    for bank in banks[1:]:
        for what in ("kind", "image_size", "fields", "depth_scale_mm"):
            if getattr(bank, what) != getattr(first, what):
                raise BankError(f"merge: {bank.path} has {what} {getattr(bank, what)}, but "
                                f"{first.path} has {getattr(first, what)}")
        if schema.parse_version(bank.schema_version)[0] != schema.parse_version(
                first.schema_version)[0]:
            raise BankError(f"merge: {bank.path} and {first.path} have different schema majors")
    return banks


def _merged_objects(banks: list[Bank]) -> dict:
    objects = {}
    for bank in banks:
        for obj in bank.objects:
            known = objects.setdefault(obj.obj_id, (obj, bank.path))
            if not known[0].same_object(obj):
                raise BankError(f"merge: object {obj.obj_id} differs between {known[1]} and "
                                f"{bank.path} ({known[0]} vs {obj})")
    return {k: v[0] for k, v in objects.items()}


def _check_keys(banks: list[Bank]) -> None:
    names = schema.ROW_KEYS[banks[0].kind]
    keys = [np.stack([b.read(n).astype(np.float64) for n in names], axis=1) for b in banks]
    owner = np.concatenate([np.full(len(k), i) for i, k in enumerate(keys)])
    rows = np.concatenate([np.arange(len(k)) for k in keys])
    allkeys = np.concatenate(keys) if keys else np.zeros((0, len(names)))
    if (pair := first_duplicate(allkeys)) is not None:
        a, b = pair
        key = dict(zip(names, allkeys[a].tolist(), strict=True))
        raise BankError(f"merge: duplicate row {key}: row {rows[a]} of {banks[owner[a]].path} "
                        f"and row {rows[b]} of {banks[owner[b]].path} (overlapping shards?)")


def _row_plan(banks: list[Bank]) -> tuple[np.ndarray, np.ndarray]:
    """(source index, source row) for every destination row, objects kept contiguous."""
    src = np.concatenate([np.full(len(b), i) for i, b in enumerate(banks)])
    row = np.concatenate([np.arange(len(b)) for b in banks])
    obj = np.concatenate([b.read("obj_id") for b in banks])
    _, first = np.unique(obj, return_index=True)
    rank = {o: r for r, o in enumerate(obj[np.sort(first)].tolist())}
    order = np.argsort(np.array([rank[o] for o in obj.tolist()]), kind="stable")
    return src[order], row[order]


def _runs(src: np.ndarray, row: np.ndarray):
    """Maximal blocks of consecutive rows of one source (at most BLOCK long)."""
    start = 0
    for i in range(1, len(src) + 1):
        if (i == len(src) or src[i] != src[start] or row[i] != row[i - 1] + 1
                or i - start == BLOCK):
            yield start, i
            start = i


def merge_banks(out: str | os.PathLike, sources: list[str | os.PathLike], *,
                overwrite: bool = False, allow_partial: bool = False) -> Path:
    """Write the merged bank to ``out`` (atomically, validated); returns its path."""
    paths = [Path(p) for p in sources]
    out = Path(out)
    refuse_input_out(out, [("source", p) for p in paths], BankError, flag="merge: output")
    digests = [sha256_file(p) if p.exists() else "" for p in paths]
    for i, d in enumerate(digests):
        if d and d in digests[:i]:
            raise BankError(f"merge: {paths[i]} is the same file as "
                            f"{paths[digests.index(d)]}")
    banks = _open_sources(paths)
    try:
        partial = check_shard_set(paths, [b.config for b in banks], allow_partial)
        objects = _merged_objects(banks)
        _check_keys(banks)
    except BaseException:
        for bank in banks:
            bank.close()
        raise
    for problem in partial:
        print(f"warning: merge --allow-partial: {problem}", file=sys.stderr)
    src, row = _row_plan(banks)
    first = banks[0]
    optional = tuple(f for f in first.fields
                     if first.kind not in schema.FIELDS_BY_NAME[f].required)
    config = {"merged_from": [b.config for b in banks]}
    if partial:  # the merged bank says that it is not a whole render
        config["incomplete_shard_set"] = partial
    writer = BankWriter(out, first.kind, first.image_size, config=config,
                        producer="template_bank merge", optional_fields=optional,
                        depth_scale_mm=first.depth_scale_mm or schema.DEFAULT_DEPTH_SCALE_MM,
                        overwrite=overwrite)
    try:
        for obj in objects.values():
            writer.add_object(obj)
        ranges: list[list] = [[] for _ in banks]
        for a, b in _runs(src, row):
            bank, rows = banks[src[a]], slice(int(row[a]), int(row[b - 1]) + 1)
            writer.append({name: bank.read(name, rows) for name in first.fields})
            ranges[src[a]].append([a, b])
        interrupt.check()
        writer.set_meta("merge_sources", [
            {"file": p.name, "sha256": d, "rows": len(bk), "dest_ranges": _join(r)}
            for p, d, bk, r in zip(paths, digests, banks, ranges, strict=True)])
    except BaseException:
        writer.abort()
        writer.partial.unlink(missing_ok=True)
        raise
    finally:
        for bank in banks:
            bank.close()
    try:
        return writer.close()
    except BaseException:
        writer.partial.unlink(missing_ok=True)  # no half-written output
        raise


def _join(ranges: list[list]) -> list[list]:
    joined: list[list] = []
    for a, b in ranges:
        if joined and joined[-1][1] == a:
            joined[-1][1] = b
        else:
            joined.append([a, b])
    return joined
