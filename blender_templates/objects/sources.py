"""Which meshes to render: BOP models folders, single mesh files, built-in objects (no bpy).

``--models`` accepts
* a BOP models folder (``obj_000005.ply`` ... + ``models_info.json``, mm, vertex colours);
* one mesh file: ``.ply``, ``.obj``, ``.stl``, ``.glb`` / ``.gltf`` (a ``models_info.json``
  beside it is used when it has an entry for the object id);
* ``builtin:NAME`` (:data:`BUILTINS`), meshes generated inside Blender that need no files.

Units (``--units``): BOP models are in mm; other files may be in mm, cm or m. ``auto`` infers the
unit (see :func:`resolve_units`). Symmetries come from ``models_info.json``
(``symmetries_continuous`` / ``symmetries_discrete``, BOP form, translations in mm).
"""

from __future__ import annotations

import math
import re
import sys
from pathlib import Path

import numpy as np

from posekit.bop.io import BopFormatError, read_models_info
from posekit.bop.ply import PlyError, read_ply_data, read_ply_header

from ..errors import InputError
from .mesh_source import MeshSource
from .procedural import parse as parse_procedural
from .training import discover_training

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".glb", ".gltf")
UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
UNITS = ("auto", *UNIT_TO_MM)
BUILTINS = ("suzanne", "torus")
TYPICAL_SIZE_MM = 150.0  # auto units: the candidate closest (log scale) to this size wins
PLAUSIBLE_MM = (5.0, 3000.0)  # bounding-box diagonals outside this range are refused
DIAMETER_RTOL = 0.05  # mesh diameter vs models_info diameter
# BOP LINEMOD object names (the models folder of "lm" / "lmo" datasets carries only ids).
LINEMOD_NAMES = {1: "ape", 2: "benchvise", 3: "bowl", 4: "camera", 5: "can", 6: "cat", 7: "cup",
                 8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher",
                 13: "iron", 14: "lamp", 15: "phone"}
_OBJ_FILE = re.compile(r"obj_(\d+)$")


def _read_models_info(path: Path) -> dict[int, dict]:
    try:
        return read_models_info(path, require_diameter=False)
    except BopFormatError as err:
        raise InputError(f"{path}: not a readable BOP models_info.json ({err})") from err


def _object_name(obj_id: int, path: Path) -> str:
    dataset = path.resolve().parent.parent.name.lower()
    if dataset in ("lm", "lmo", "linemod") and obj_id in LINEMOD_NAMES:
        return LINEMOD_NAMES[obj_id]
    return path.stem


def _from_folder(folder: Path, obj_ids: list[int] | None, units: str) -> list[MeshSource]:
    info_path = folder / "models_info.json"
    info = _read_models_info(info_path) if info_path.exists() else {}
    if not info_path.exists():  # said once, by name: symmetries feed the pose errors
        print(f"warning: {folder} has no models_info.json: the objects get no symmetries "
              f"(symmetric objects will be scored as asymmetric) and diameters measured from "
              f"the meshes", file=sys.stderr)
    files = {}
    for path in sorted(folder.iterdir()):
        match = _OBJ_FILE.match(path.stem)
        if match and path.suffix.lower() in MESH_SUFFIXES:
            files.setdefault(int(match.group(1)), path)
    if not files:
        raise InputError(f"{folder}: no obj_XXXXXX.{{ply,obj,stl,glb,gltf}} meshes in this "
                         f"folder (expected a BOP models folder)")
    wanted = sorted(files) if obj_ids is None else list(obj_ids)
    missing = [i for i in wanted if i not in files]
    if missing:
        raise InputError(f"{folder}: no mesh for object id(s) {missing}; available: "
                         f"{sorted(files)}")
    return [MeshSource(i, _object_name(i, files[i]), files[i], None, units, info.get(i, {}))
            for i in wanted]


def _from_file(path: Path, obj_ids: list[int] | None, units: str) -> list[MeshSource]:
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{path}: unsupported mesh format {path.suffix!r}; supported: "
                         f"{', '.join(MESH_SUFFIXES)} (or a BOP models folder, or builtin:NAME)")
    if obj_ids is not None and len(obj_ids) != 1:
        raise InputError(f"{path}: one mesh file is one object, but --obj-ids lists {obj_ids}")
    match = _OBJ_FILE.match(path.stem)
    obj_id = obj_ids[0] if obj_ids else int(match.group(1)) if match else 1
    info_path = path.parent / "models_info.json"
    info = _read_models_info(info_path).get(obj_id, {}) if info_path.exists() else {}
    return [MeshSource(obj_id, _object_name(obj_id, path), path, None, units, info)]


def discover(models: str, obj_ids: list[int] | None = None,
             units: str = "auto") -> list[MeshSource]:
    """The objects named by ``--models`` (and ``--obj-ids``), in render order."""
    if units not in UNITS:
        raise InputError(f"--units {units!r}: expected one of {', '.join(UNITS)}")
    if obj_ids is not None and len(set(obj_ids)) != len(obj_ids):
        raise InputError(f"--obj-ids {obj_ids}: duplicate ids")
    if models.startswith("training:"):
        return discover_training(models, obj_ids)
    if models.startswith("builtin:"):
        name = models.split(":", 1)[1]
        if name.startswith("proc:"):
            try:
                parse_procedural(name)
            except ValueError as err:
                raise InputError(f"--models {models}: {err}") from err
        elif name not in BUILTINS:
            raise InputError(f"--models {models}: unknown built-in object; available: "
                             f"{', '.join('builtin:' + b for b in BUILTINS)}")
        if obj_ids is not None and len(obj_ids) != 1:
            raise InputError(f"--models {models} is one object, but --obj-ids lists {obj_ids}")
        return [MeshSource(obj_ids[0] if obj_ids else 1, name, None, name, "mm", {})]
    path = Path(models)
    if not path.exists():
        raise InputError(f"--models {models}: no such file or folder")
    sources = _from_folder(path, obj_ids, units) if path.is_dir() else _from_file(
        path, obj_ids, units)
    for source in sources:  # Blender's PLY importer aborts the process on a bad header
        if source.path.suffix.lower() == ".ply":
            check_ply_header(source.path, source.label)
    return sources


def resolve_units(source: MeshSource, diameter_file_units: float) -> str:
    """The unit of ``source``'s file, given the mesh diameter measured in file units.

    ``auto``: with a models_info diameter (mm), the unit that reproduces it within 5 %; without,
    the unit whose size is closest (log scale) to a typical object (150 mm). Either way the
    result must give a plausible size (5 mm .. 3 m), else :class:`InputError`. An explicit
    unit is checked against the models_info diameter too.
    """
    d = float(diameter_file_units)
    expected = source.info.get("diameter")
    candidates = list(UNIT_TO_MM) if source.units == "auto" else [source.units]
    if expected:
        matching = [u for u in candidates
                    if abs(d * UNIT_TO_MM[u] - expected) <= DIAMETER_RTOL * expected]
        if not matching:
            sizes = ", ".join(f"{d * UNIT_TO_MM[u]:.4g} mm if {u}" for u in candidates)
            raise InputError(f"{source.label}: implausible units: the mesh diameter is {d:.4g} "
                             f"file units ({sizes}) but models_info.json says "
                             f"{expected:.4g} mm; pass the right --units or fix the file")
        unit = matching[0]
    else:
        unit = min(candidates,
                   key=lambda u: abs(math.log(max(d * UNIT_TO_MM[u], 1e-12) / TYPICAL_SIZE_MM)))
    size_mm = d * UNIT_TO_MM[unit]
    if not PLAUSIBLE_MM[0] <= size_mm <= PLAUSIBLE_MM[1]:
        raise InputError(f"{source.label}: implausible units: diameter {size_mm:.4g} mm with "
                         f"--units {unit} (expected {PLAUSIBLE_MM[0]:g} mm .. "
                         f"{PLAUSIBLE_MM[1]:g} mm); pass the right --units")
    return unit


def ply_texture_file(path: Path) -> Path | None:
    """The texture a PLY header names (``comment TextureFile NAME``), resolved beside it."""
    if path.suffix.lower() != ".ply":
        return None
    try:
        comments = read_ply_header(path).comments
    except PlyError:
        return None  # a bad header is check_ply_header's to report
    for comment in comments:
        parts = comment.split(None, 1)
        if len(parts) == 2 and parts[0].lower() == "texturefile":
            return path.parent / parts[1]
    return None


def _ply_vertices(path: Path) -> np.ndarray | None:
    """(N, 3) float64 x, y, z of a PLY file's vertices, or None when it has none."""
    vertex = read_ply_data(path, ("vertex",)).elements.get("vertex", {})
    if not all(c in vertex for c in "xyz"):
        return None
    return np.stack([np.asarray(vertex[c], dtype=np.float64) for c in "xyz"], axis=1)


def non_finite_vertices(path: Path) -> int:
    """Number of vertices with NaN / inf coordinates in a PLY or OBJ file (importers silently
    turn them into numbers); 0 for other formats, which are checked after import."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".ply":
            v = _ply_vertices(path)
            return 0 if v is None else int((~np.isfinite(v).all(axis=1)).sum())
        if suffix == ".obj":
            bad = 0
            with open(path, encoding="latin-1") as handle:
                for line in handle:
                    if line.startswith("v "):
                        bad += not all(math.isfinite(float(x)) for x in line.split()[1:4])
            return bad
    except (ValueError, IndexError, KeyError, OSError):
        return 0  # unreadable here: the importer reports it
    return 0


def check_ply_header(path: Path, label: str) -> None:
    """InputError naming the object (``label``) and the header line unless the PLY header is
    well formed and a binary body holds at least the bytes its fixed-size elements declare
    (:func:`posekit.bop.ply.read_ply_header`)."""
    try:
        read_ply_header(path)
    except PlyError as err:
        raise InputError(f"{label}: {err.reason}") from None
