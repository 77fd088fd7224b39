"""The objects table (``/objects``): one row per object, with its row range in the bank."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import h5py
import numpy as np

from posekit.geometry.symmetry import SYMMETRY_KEYS, symmetry_problem

from .exceptions import BankError
from .h5util import read_str_column, write_str_column
from .schema import OBJECT_COLUMNS

OBJECT_COLUMNS_REQUIRED = tuple(OBJECT_COLUMNS)

@dataclass
class ObjectInfo:
    """Metadata of one object of a bank.

    ``symmetry`` follows BOP's ``models_info.json``: optional ``symmetries_continuous`` (list of
    ``{"axis": [x, y, z], "offset": [x, y, z] (mm)}``) and ``symmetries_discrete`` (list of 16
    floats, a row-major 4x4 transform with translation in mm). ``{}`` means not symmetric.
    ``mesh_sha256`` is the sha256 of the source mesh file ("" for real data without a mesh) and
    ``mesh_units`` the unit that file was written in (the renderer converts it to mm).
    """

    obj_id: int
    name: str
    diameter_mm: float
    symmetry: dict = field(default_factory=dict)
    mesh_sha256: str = ""
    mesh_units: str = "mm"

    def __post_init__(self) -> None:
        self.obj_id = int(self.obj_id)
        self.diameter_mm = float(self.diameter_mm)
        if not self.name:
            raise ValueError(f"object {self.obj_id}: empty name")
        if not np.isfinite(self.diameter_mm) or self.diameter_mm <= 0:
            raise ValueError(f"object {self.obj_id} ({self.name}): diameter_mm must be a positive "
                             f"number, got {self.diameter_mm}")
        unknown = set(self.symmetry) - set(SYMMETRY_KEYS)
        if unknown:
            raise ValueError(f"object {self.obj_id} ({self.name}): unknown symmetry keys "
                             f"{sorted(unknown)}; expected {SYMMETRY_KEYS}")
        if problem := symmetry_problem(self.symmetry):
            raise ValueError(f"object {self.obj_id} ({self.name}): {problem}")

    @property
    def is_symmetric(self) -> bool:
        return any(self.symmetry.get(k) for k in SYMMETRY_KEYS)

    def same_object(self, other: ObjectInfo) -> bool:
        """Equal metadata (what must agree between shards or when resuming)."""
        return asdict(self) == asdict(other)


def write_objects(group: h5py.Group, objects: list[ObjectInfo], row_start: np.ndarray,
                  row_count: np.ndarray) -> None:
    """Write (or rewrite) the table in ``group`` (normally ``/objects``)."""
    for name in list(group.keys()):
        del group[name]
    group.create_dataset("obj_id", data=np.array([o.obj_id for o in objects], np.int32))
    write_str_column(group, "name", [o.name for o in objects])
    group.create_dataset("diameter_mm", data=np.array([o.diameter_mm for o in objects],
                                                      np.float64))
    write_str_column(group, "symmetry", [json.dumps(o.symmetry, sort_keys=True) for o in objects])
    write_str_column(group, "mesh_sha256", [o.mesh_sha256 for o in objects])
    write_str_column(group, "mesh_units", [o.mesh_units for o in objects])
    group.create_dataset("row_start", data=np.asarray(row_start, np.int64))
    group.create_dataset("row_count", data=np.asarray(row_count, np.int64))


def read_objects(group: h5py.Group) -> tuple[list[ObjectInfo], np.ndarray, np.ndarray]:
    """Read the table: (objects, row_start, row_count)."""
    ids = group["obj_id"][()]
    names = read_str_column(group["name"])
    diam = group["diameter_mm"][()]
    sym = read_str_column(group["symmetry"])
    sha = read_str_column(group["mesh_sha256"])
    units = read_str_column(group["mesh_units"])
    objects = [ObjectInfo(int(ids[i]), names[i], float(diam[i]), json.loads(sym[i]), sha[i],
                          units[i]) for i in range(len(ids))]
    return objects, group["row_start"][()], group["row_count"][()]


def update_ranges(group: h5py.Group, obj_ids: list[int], row_start: np.ndarray,
                  row_count: np.ndarray) -> bool:
    """Overwrite the row ranges in place if the table lists ``obj_ids`` in this order; False
    when it does not (then :func:`write_objects` rewrites it). Unlike the rewrite, which deletes
    the table first, an interrupt here cannot leave a half-written table (and lose the bank's
    object metadata, so that a resume has to start over)."""
    if not obj_ids or any(c not in group for c in OBJECT_COLUMNS_REQUIRED):
        return False
    if not np.array_equal(group["obj_id"][()], obj_ids):
        return False
    group["row_start"][...] = np.asarray(row_start, np.int64)
    group["row_count"][...] = np.asarray(row_count, np.int64)
    return True


def object_runs(obj_ids: np.ndarray) -> tuple[list[int], list[int]]:
    """(object ids in row order, their row counts) of rows whose objects are contiguous: the
    row ranges that the rows themselves imply. Raises ``ValueError`` if they are not contiguous."""
    ids = np.asarray(obj_ids)
    if len(ids) == 0:
        return [], []
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    order = ids[starts].tolist()
    if len(set(order)) != len(order):
        raise ValueError(f"the rows of an object are not contiguous (objects in row order: "
                         f"{order})")
    return order, np.diff(np.r_[starts, len(ids)]).tolist()


def contiguous_order(order: list[int], obj_ids: np.ndarray, where) -> list[int]:
    """The object order (``order``, ids in row order) after a batch of rows ``obj_ids``;
    rows of one object must stay contiguous (``where`` names the file in the refusal)."""
    order = list(order)
    runs = obj_ids[np.r_[True, obj_ids[1:] != obj_ids[:-1]]].tolist()
    previous = order[-1] if order else None
    started = set(order)
    for obj_id in runs:
        if obj_id == previous:
            continue
        if obj_id in started:
            raise BankError(f"{where}: rows of object {obj_id} must be contiguous, but rows of "
                            f"object {previous} came in between; write objects one after "
                            f"another, or write shards and join them with "
                            f"`python -m template_bank merge`")
        started.add(obj_id)
        order.append(obj_id)
        previous = obj_id
    return order
