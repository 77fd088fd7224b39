"""BOP file I/O in numpy: JSON files, ``models_info.json`` and the PLY object models.

Used by both sides (``matcher`` reads BOP datasets, ``blender_templates`` reads models_info
next to the meshes it renders); errors are :class:`BopFormatError` / :class:`PlyError`, whose
messages name the file.

PLY reader for BOP object models (triangle meshes in mm).

BOP ships its CAD models as PLY files (``models/obj_000006.ply``), ASCII or binary little-endian,
with vertex positions ``x y z`` in millimetres, optional normals and colours, and triangle faces
``vertex_indices``. Only what pose tools need is read: positions and triangles.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from posekit.geometry.symmetry import SYMMETRY_KEYS, symmetry_problem

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


class BopFormatError(ValueError):
    """A BOP file or folder is missing or malformed; the message names it."""


def read_json(path: Path):
    """Parse a JSON file; a missing or damaged file raises :class:`BopFormatError`."""
    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: file not found")
    try:
        return json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise BopFormatError(f"{path}: not valid JSON ({err})") from None


def int_keys(data, path: Path) -> dict:
    if not isinstance(data, dict):
        raise BopFormatError(f"{path}: expected a JSON object keyed by image id")
    try:
        return {int(k): v for k, v in data.items()}
    except ValueError:
        raise BopFormatError(f"{path}: keys must be integer ids") from None


def read_models_info(path: Path, *, require_diameter: bool = True) -> dict[int, dict]:
    """``models_info.json``: obj id -> dict with ``diameter`` (mm), bounding box and optional
    ``symmetries_continuous`` / ``symmetries_discrete`` (BOP form). Every entry must be an
    object; with ``require_diameter`` each must have a positive ``diameter``."""
    path = Path(path)
    info = int_keys(read_json(path), path)
    for obj_id, entry in info.items():
        if not isinstance(entry, dict):
            raise BopFormatError(f"{path}: object {obj_id} is not a JSON object")
        if require_diameter and not float(entry.get("diameter", 0)) > 0:
            raise BopFormatError(f"{path}: object {obj_id} has no positive 'diameter'")
        if problem := symmetry_problem({k: entry[k] for k in SYMMETRY_KEYS if k in entry}):
            raise BopFormatError(f"{path}: object {obj_id}: {problem}")
    return info


class PlyError(ValueError):
    """The file is not a PLY triangle mesh this reader understands (message names the file)."""


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh.

    Attributes
    ----------
    vertices_mm : np.ndarray
        (N, 3) float64 vertex positions in the model frame, mm.
    faces : np.ndarray
        (M, 3) int64 vertex indices of the triangles.
    path : str
        Source file.
    """

    vertices_mm: np.ndarray
    faces: np.ndarray
    path: str = ""


@dataclass
class _Element:
    name: str
    count: int
    props: list  # (name, dtype) or (name, ("list", count_dtype, item_dtype))


def _parse_header(raw: bytes, path: Path) -> tuple[str, list[_Element], int]:
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise PlyError(f"{path}: not a PLY file (no 'ply' magic or no 'end_header')")
    body_start = raw.index(b"\n", end) + 1
    fmt, elements = "", []
    for line in raw[:end].decode("ascii", "replace").splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append(_Element(words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            if words[1] == "list":
                elements[-1].props.append((words[4], ("list", _PLY_TYPES[words[2]],
                                                      _PLY_TYPES[words[3]])))
            else:
                elements[-1].props.append((words[2], _PLY_TYPES[words[1]]))
    if fmt not in ("ascii", "binary_little_endian"):
        raise PlyError(f"{path}: PLY format {fmt!r} is not supported (ascii, "
                       f"binary_little_endian)")
    return fmt, elements, body_start


def _faces_from_rows(rows: np.ndarray, path: Path) -> np.ndarray:
    if rows.size and not np.all(rows[:, 0] == 3):
        raise PlyError(f"{path}: only triangle faces are supported")
    return rows[:, 1:4].astype(np.int64)


def _read_ascii(text: bytes, elements: list[_Element], path: Path) -> dict:
    lines = text.decode("ascii", "replace").splitlines()
    out, pos = {}, 0
    for el in elements:
        block = lines[pos:pos + el.count]
        pos += el.count
        if el.name == "vertex":
            names = [p[0] for p in el.props]
            data = np.array([ln.split()[:len(names)] for ln in block], dtype=np.float64)
            out["vertex"] = data[:, [names.index(c) for c in "xyz"]]
        elif el.name == "face":
            first = [ln.split() for ln in block]
            out["face"] = _faces_from_rows(np.array([f[:4] for f in first], dtype=np.int64), path)
    return out


def _read_binary(body: bytes, elements: list[_Element], path: Path) -> dict:
    out, offset = {}, 0
    for el in elements:
        if any(isinstance(p[1], tuple) for p in el.props):
            if el.name != "face" or len(el.props) != 1:
                raise PlyError(f"{path}: binary element {el.name!r} with list properties is "
                               f"not supported")
            _, count_t, item_t = el.props[0][1]
            dtype = np.dtype([("n", "<" + count_t), ("idx", "<" + item_t, (3,))])
            rows = np.frombuffer(body, dtype, el.count, offset)
            offset += dtype.itemsize * el.count
            faces = np.concatenate([rows["n"][:, None].astype(np.int64),
                                    rows["idx"].astype(np.int64)], axis=1)
            out["face"] = _faces_from_rows(faces, path)
            continue
        dtype = np.dtype([(name, "<" + t) for name, t in el.props])
        rows = np.frombuffer(body, dtype, el.count, offset)
        offset += dtype.itemsize * el.count
        if el.name == "vertex":
            out["vertex"] = np.stack([rows[c].astype(np.float64) for c in "xyz"], axis=1)
    return out


def read_ply(path: str | Path) -> Mesh:
    """Read a PLY triangle mesh.

    Parameters
    ----------
    path : str or Path
        PLY file, ASCII or binary little-endian (BOP models: mm).

    Returns
    -------
    Mesh
        Vertices (N, 3) float64 in the file's unit (mm for BOP) and faces (M, 3) int64.
    """
    path = Path(path)
    if not path.is_file():
        raise PlyError(f"{path}: model file not found")
    raw = path.read_bytes()
    fmt, elements, start = _parse_header(raw, path)
    reader = _read_ascii if fmt == "ascii" else _read_binary
    try:
        data = reader(raw[start:], elements, path)
    except (ValueError, IndexError, KeyError) as err:
        raise PlyError(f"{path}: damaged PLY body ({err})") from None
    if "vertex" not in data or "face" not in data:
        raise PlyError(f"{path}: needs 'vertex' (x, y, z) and 'face' (vertex_indices) elements")
    faces = data["face"]
    if faces.size and (faces.min() < 0 or faces.max() >= len(data["vertex"])):
        raise PlyError(f"{path}: face indices outside the vertex list")
    return Mesh(data["vertex"], faces, str(path))
