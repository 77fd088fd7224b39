"""Which templates a render job produces: objects x viewpoints, split into shards, minus the
rows a resumed bank already holds (numpy only).

The global template list is object-major, then the viewpoint order of
``posekit.geometry.sphere.TemplateViews`` (view-major, in-plane minor). It is cut into
``num_shards`` contiguous chunks at base-view boundaries (all in-plane variants of a view stay
in one shard, so ``--inplane rotate`` renders each base view once), balanced by template count:
concatenating the shards in order gives the global list, and each object's rows stay
contiguous after ``python -m template_bank merge``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posekit.geometry.sphere import TemplateViews


@dataclass(frozen=True)
class Group:
    """Templates of one object and one base view: ``rows`` index into the object's views."""

    obj_index: int
    rows: np.ndarray  # (k,) int64, ascending (in-plane order)


def _view_groups(views: TemplateViews) -> list[np.ndarray]:
    keys = np.stack([views.level.astype(np.int64), views.view_id.astype(np.int64)], axis=1)
    change = np.r_[True, np.any(keys[1:] != keys[:-1], axis=1)]
    starts = np.flatnonzero(change)
    ends = np.r_[starts[1:], len(keys)]
    return [np.arange(a, b) for a, b in zip(starts.tolist(), ends.tolist(), strict=True)]


def shard_groups(num_objects: int, views: TemplateViews, num_shards: int = 1,
                 shard_index: int = 0) -> list[Group]:
    """The base-view groups of shard ``shard_index`` of ``num_shards``, in global order.

    A group belongs to shard ``floor(first_template_index * num_shards / total)``: contiguous,
    deterministic, and shards differ in size by at most one group.
    """
    if not (isinstance(num_shards, int) and num_shards >= 1):
        raise ValueError(f"--num-shards must be an int >= 1, got {num_shards!r}")
    if not (isinstance(shard_index, int) and 0 <= shard_index < num_shards):
        raise ValueError(f"--shard-index must be in [0, {num_shards - 1}], got {shard_index!r}")
    per_object = _view_groups(views)
    groups, starts = [], []
    start = 0
    for obj in range(num_objects):
        for rows in per_object:
            groups.append(Group(obj, rows))
            starts.append(start)
            start += len(rows)
    total = start
    return [g for g, s in zip(groups, starts, strict=True)
            if (s * num_shards) // total == shard_index]


def row_keys(obj_id: int, views: TemplateViews, rows: np.ndarray) -> list[tuple]:
    """Bank row keys ``(obj_id, level, view_id, inplane_deg as float32)`` of some rows."""
    inplane = views.inplane_deg[rows].astype(np.float32)
    return [(int(obj_id), int(lv), int(vid), float(ip)) for lv, vid, ip in
            zip(views.level[rows].tolist(), views.view_id[rows].tolist(), inplane.tolist(),
                strict=True)]


def existing_keys(columns: dict[str, np.ndarray]) -> set[tuple]:
    """Keys of committed rows from ``BankWriter.existing("obj_id", "level", "view_id",
    "inplane_deg")``."""
    return set(zip(columns["obj_id"].astype(int).tolist(), columns["level"].astype(int).tolist(),
                   columns["view_id"].astype(int).tolist(),
                   columns["inplane_deg"].astype(np.float32).astype(float).tolist(),
                   strict=True))


def remaining(groups: list[Group], obj_ids: list[int], views: TemplateViews,
              done: set[tuple]) -> tuple[list[Group], int]:
    """Groups minus the rows in ``done``; returns (groups left, number of rows skipped).

    Raises ValueError unless the done rows are a prefix of the planned ones (a resumed bank
    must come from the same shard plan, which the stored config normally guarantees).
    """
    left, skipped, seen_missing = [], 0, False
    planned = set()
    for g in groups:
        keys = row_keys(obj_ids[g.obj_index], views, g.rows)
        planned.update(keys)
        have = np.array([k in done for k in keys], bool)
        first_missing = int(np.argmin(have)) if not have.all() else len(have)
        if have[first_missing:].any() or (seen_missing and have.any()):
            raise ValueError("the bank being resumed is not a prefix of this job's templates "
                             "(rows are missing before rows that are present)")
        skipped += int(have.sum())
        if not have.all():
            seen_missing = True
            left.append(Group(g.obj_index, g.rows[~have]))
    extra = done - planned
    if extra:
        raise ValueError(f"the bank being resumed holds {len(extra)} rows this job would not "
                         f"render (e.g. {sorted(extra)[0]}): other shard or viewpoints")
    return left, skipped
