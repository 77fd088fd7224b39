"""The project's one PLY parser: BOP object models and any PLY mesh the renderer is given.

A PLY file is a text header (``ply``, ``format``, ``element NAME COUNT``, ``property TYPE
NAME`` or ``property list COUNT_TYPE ITEM_TYPE NAME``, ``comment``, ``obj_info``,
``end_header``) followed by a body in one of three formats: ``ascii``, ``binary_little_endian``
or ``binary_big_endian``. Three levels, each built on the one before:

* :func:`read_ply_header` -- the header alone, strictly checked (a message names the file and
  the header line), and a binary body at least as long as its fixed-size elements declare.
  The renderer runs it before Blender's importer, which aborts the process on a bad header.
* :func:`read_ply_data` -- every element's properties as arrays, whatever the element.
* :func:`read_ply` -- a triangle mesh (:class:`Mesh`): BOP models are in mm, with optional
  per-vertex normals, colours and texture coordinates.

Errors are :class:`PlyError`, whose message starts with the file's path.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
_KEYWORDS = ("comment", "obj_info", "format", "element", "property", "end_header")
_MAX_HEADER_LINES = 10_000  # a header longer than this is taken for a file without end_header
# (normals, colours, texture coordinates): the vertex property names read by read_ply
_NORMALS = ("nx", "ny", "nz")
_COLOURS = ("red", "green", "blue")
_TEXCOORDS = (("s", "t"), ("u", "v"), ("texture_u", "texture_v"))


class PlyError(ValueError):
    """The file is not a PLY file this reader understands; the message names the file.

    ``path`` is the file, ``reason`` the message without it (for callers that name the file
    their own way)."""

    def __init__(self, path: str | Path, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = str(path), reason


@dataclass(frozen=True)
class PlyProperty:
    """One property: ``dtype`` is a numpy type code without byte order (``"f4"``); a list
    property has the type of its item count in ``count_dtype``."""

    name: str
    dtype: str
    count_dtype: str | None = None

    @property
    def is_list(self) -> bool:
        return self.count_dtype is not None


@dataclass(frozen=True)
class PlyElement:
    name: str
    count: int
    properties: list[PlyProperty] = field(default_factory=list)

    def row_bytes(self) -> int | None:
        """Bytes of one binary row, or None when a list property makes rows vary."""
        if any(p.is_list for p in self.properties):
            return None
        return sum(np.dtype(p.dtype).itemsize for p in self.properties)


@dataclass(frozen=True)
class PlyHeader:
    """A parsed header: ``body_offset`` is the byte where the body starts; ``comments`` the
    text after each ``comment`` keyword (e.g. ``TextureFile NAME``)."""

    path: str
    format: str
    elements: tuple[PlyElement, ...]
    comments: tuple[str, ...]
    body_offset: int


@dataclass(frozen=True)
class PlyData:
    """A PLY file's contents: element name -> property name -> values. A scalar property is an
    (N,) array; a list property an (N, K) array when every row has K items, else a list of N
    1-D arrays. Binary values keep the file's type (native byte order); ASCII integers get
    their declared type and ASCII floats stay float64, the precision of the text."""

    header: PlyHeader
    elements: dict[str, dict[str, np.ndarray | list[np.ndarray]]]


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh.

    Attributes
    ----------
    vertices_mm : np.ndarray
        (N, 3) float64 vertex positions in the model frame, mm (the file's unit; BOP: mm).
    faces : np.ndarray
        (M, 3) int64 vertex indices of the triangles.
    path : str
        Source file.
    normals : np.ndarray or None
        (N, 3) float64 per-vertex normals (``nx ny nz``), when the file has them.
    colours : np.ndarray or None
        (N, 3) or (N, 4) per-vertex ``red green blue [alpha]`` in the file's type (BOP: uint8,
        0..255), when the file has them.
    texcoords : np.ndarray or None
        (N, 2) float64 per-vertex texture coordinates (``s t``, ``u v`` or ``texture_u
        texture_v``), when the file has them.
    """

    vertices_mm: np.ndarray
    faces: np.ndarray
    path: str = ""
    normals: np.ndarray | None = None
    colours: np.ndarray | None = None
    texcoords: np.ndarray | None = None


def _header_line(words: list[str], number: int, path: Path, elements: list[PlyElement]) -> str:
    """Check one header line and add what it declares to ``elements``; returns the format of a
    'format' line, else ''."""
    def bad(why: str) -> PlyError:
        return PlyError(path, f"bad PLY header, line {number} {' '.join(words)!r}: {why}")

    if not words or words[0] not in _KEYWORDS:
        raise bad(f"expected one of {', '.join(_KEYWORDS)}")
    if words[0] == "format":
        if len(words) != 3 or words[1] not in FORMATS:
            raise bad(f"expected 'format {{{'|'.join(FORMATS)}}} 1.0'")
        return words[1]
    if words[0] == "element":
        if len(words) != 3 or not words[2].isdigit():
            raise bad("expected 'element NAME COUNT' with a non-negative integer COUNT")
        elements.append(PlyElement(words[1], int(words[2])))
    elif words[0] == "property":
        is_list = words[1:2] == ["list"]
        types = words[2:4] if is_list else words[1:2]
        if not elements:
            raise bad("a property before any element")
        if len(words) != (5 if is_list else 3) or any(t not in TYPES for t in types):
            raise bad(f"expected 'property TYPE NAME' or 'property list TYPE TYPE NAME', "
                      f"TYPE one of {', '.join(TYPES)}")
        if is_list and TYPES[types[0]][0] == "f":
            raise bad("a list's item count must have an integer type")
        prop = (PlyProperty(words[4], TYPES[types[1]], TYPES[types[0]]) if is_list
                else PlyProperty(words[2], TYPES[types[0]]))
        elements[-1].properties.append(prop)
    return ""


def _check_body_size(header: PlyHeader, body_bytes: int) -> None:
    if header.format == "ascii":
        return
    need = 0
    for el in header.elements:  # fixed-size elements up to the first one with a list
        row = el.row_bytes()
        if row is None:
            break
        need += el.count * row
    if body_bytes < need:
        declared = ", ".join(f"{el.count} {el.name}" for el in header.elements)
        raise PlyError(header.path, f"truncated PLY: the header declares {need} bytes of "
                                    f"{declared} data, the file holds {body_bytes}")


def read_ply_header(path: str | Path) -> PlyHeader:
    """The checked header of a PLY file (see the module docstring); :class:`PlyError` names
    the file and, for a bad line, its number and text."""
    path = Path(path)
    if not path.is_file():
        raise PlyError(path, "PLY file not found")
    elements: list[PlyElement] = []
    comments, fmt = [], ""
    with open(path, "rb") as handle:
        first = handle.readline()
        if first.strip() != b"ply":
            raise PlyError(path, f"not a PLY file (line 1 is {first[:40]!r}, expected 'ply')")
        for number in range(2, _MAX_HEADER_LINES):
            raw = handle.readline()
            if not raw:
                break
            text = raw.decode("latin-1")
            words = text.split()
            if words == ["end_header"]:
                if not fmt:
                    raise PlyError(path, "PLY header has no 'format' line")
                header = PlyHeader(str(path), fmt, tuple(elements), tuple(comments),
                                   handle.tell())
                _check_body_size(header, path.stat().st_size - header.body_offset)
                return header
            if words[:1] == ["comment"]:
                comments.append(text.strip()[len("comment"):].strip())
            fmt = _header_line(words, number, path, elements) or fmt
    raise PlyError(path, "PLY header has no end_header (truncated file?)")


def _typed(values: np.ndarray, dtype: str) -> np.ndarray:
    # floats as read (binary: the file's type; ASCII: float64, the text's precision),
    # integers in their declared type
    return values if dtype[0] == "f" else values.astype(dtype)


def _empty(el: PlyElement) -> dict:
    return {p.name: np.zeros((0, 0) if p.is_list else 0, p.dtype) for p in el.properties}


def _columns(rows: list[list], el: PlyElement) -> dict:
    """Rows of per-property values (scalars, or 1-D arrays for lists) -> property columns."""
    if not rows:
        return _empty(el)
    out = {}
    for j, p in enumerate(el.properties):
        col = [_typed(np.asarray(r[j]), p.dtype) for r in rows]
        uniform = p.is_list and len({len(v) for v in col}) == 1
        out[p.name] = np.stack(col) if not p.is_list or uniform else col
    return out


def _read_ascii(tokens: list[str], pos: int, el: PlyElement) -> tuple[dict, int]:
    """One element from ASCII tokens starting at ``pos``; returns its properties and the
    position after it. Rows whose lists all have the first row's lengths (triangle meshes)
    are converted in one go."""
    if not el.count:
        return _empty(el), pos
    counts, at = [], pos
    for p in el.properties:  # the first row's list lengths
        counts.append(int(tokens[at]) if p.is_list else 0)
        at += 1 + counts[-1] if p.is_list else 1
    end = pos + el.count * (at - pos)
    if end <= len(tokens):
        rows = np.array(tokens[pos:end], dtype=np.float64).reshape(el.count, at - pos)
        out, col = {}, 0
        for p, n in zip(el.properties, counts, strict=True):
            if p.is_list and not np.all(rows[:, col] == n):
                break  # rows of several lengths
            first = col + p.is_list
            out[p.name] = _typed(rows[:, first:first + n] if p.is_list else rows[:, col],
                                 p.dtype)
            col = first + (n if p.is_list else 1)
        else:
            return out, end
    rows = []
    for _ in range(el.count):  # row by row: lists of several lengths (mixed polygons)
        row = []
        for p in el.properties:
            n = int(tokens[pos]) if p.is_list else 1
            pos += p.is_list
            if pos + n > len(tokens):
                raise ValueError(f"element {el.name!r} runs past the end of the file")
            values = np.array(tokens[pos:pos + n], dtype=np.float64)
            row.append(values if p.is_list else values[0])
            pos += n
        rows.append(row)
    return _columns(rows, el), pos


def _binary_dtype(el: PlyElement, endian: str, counts: list[int]) -> np.dtype:
    """Row dtype with list property j ``counts[j]`` items long (positional field names:
    property names may clash with the count fields')."""
    fields = []
    for j, p in enumerate(el.properties):
        if p.is_list:
            fields += [(f"n{j}", endian + p.count_dtype), (f"p{j}", endian + p.dtype,
                                                           (counts[j],))]
        else:
            fields.append((f"p{j}", endian + p.dtype))
    return np.dtype(fields)


def _read_binary(body: memoryview, offset: int, el: PlyElement, endian: str) -> tuple[dict, int]:
    """One binary element from ``offset``; returns its properties and the offset after it.
    Rows whose lists all have the first row's lengths (triangle meshes) are read in one go."""
    if not el.count:
        return _empty(el), offset
    counts, at = [], offset
    for p in el.properties:  # the first row's list lengths
        n = int(np.frombuffer(body, endian + p.count_dtype, 1, at)[0]) if p.is_list else 0
        counts.append(n)
        at += (np.dtype(p.count_dtype).itemsize + n * np.dtype(p.dtype).itemsize
               if p.is_list else np.dtype(p.dtype).itemsize)
    dtype = _binary_dtype(el, endian, counts)
    end = offset + dtype.itemsize * el.count
    if end <= len(body):  # else truncated, or rows of several lengths
        rows = np.frombuffer(body, dtype, el.count, offset)
        if all(np.all(rows[f"n{j}"] == n) for j, (p, n) in
               enumerate(zip(el.properties, counts, strict=True)) if p.is_list):
            return {p.name: rows[f"p{j}"].astype(p.dtype)
                    for j, p in enumerate(el.properties)}, end
    rows = []
    for _ in range(el.count):  # row by row: lists of several lengths (mixed polygons)
        row = []
        for p in el.properties:
            n = 1
            if p.is_list:
                n = int(np.frombuffer(body, endian + p.count_dtype, 1, offset)[0])
                offset += np.dtype(p.count_dtype).itemsize
            values = np.frombuffer(body, endian + p.dtype, n, offset).astype(p.dtype)
            row.append(values if p.is_list else values[0])
            offset += n * np.dtype(p.dtype).itemsize
        rows.append(row)
    return _columns(rows, el), offset


def read_ply_data(path: str | Path, names: Collection[str] | None = None) -> PlyData:
    """Every element of a PLY file (see :class:`PlyData`); with ``names``, reading stops after
    the last of those elements (earlier ones are still parsed: a body has no index)."""
    header = read_ply_header(path)
    wanted = {el.name for el in header.elements}
    if names is not None:
        wanted &= set(names)
    out: dict[str, dict] = {}
    with open(header.path, "rb") as handle:
        handle.seek(header.body_offset)
        body = handle.read()
    if header.format == "ascii":
        source, read = body.decode("latin-1").split(), _read_ascii
    else:
        source, read = memoryview(body), partial(_read_binary, endian=FORMATS[header.format])
    at = 0  # token (ASCII) or byte (binary) where the next element starts
    try:
        for el in header.elements:
            if not wanted - out.keys():
                break
            out[el.name], at = read(source, at, el)
    except (ValueError, IndexError, TypeError) as err:
        raise PlyError(path, f"damaged PLY body ({err})") from None
    return PlyData(header, {k: v for k, v in out.items() if k in wanted})


def _vertex_columns(vertex: dict, names: tuple[str, ...], dtype=np.float64) -> np.ndarray | None:
    if not all(n in vertex for n in names):
        return None
    return np.stack([np.asarray(vertex[n], dtype=dtype) for n in names], axis=1)


def _triangles(face: dict, n_vertices: int, path: Path) -> np.ndarray:
    indices = face.get("vertex_indices", face.get("vertex_index"))
    if indices is None:
        raise PlyError(path, "needs 'vertex' (x, y, z) and 'face' (vertex_indices) elements")
    if isinstance(indices, list) or (indices.size and indices.shape[1] != 3):
        raise PlyError(path, "only triangle faces are supported")
    faces = indices.astype(np.int64).reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):
        raise PlyError(path, "face indices outside the vertex list")
    return faces


def read_ply(path: str | Path) -> Mesh:
    """Read a PLY triangle mesh.

    Parameters
    ----------
    path : str or Path
        PLY file, ASCII or binary of either byte order (BOP models: mm).

    Returns
    -------
    Mesh
        Vertices (N, 3) float64 in the file's unit (mm for BOP), faces (M, 3) int64, and the
        normals, colours and texture coordinates the file has.
    """
    path = Path(path)
    data = read_ply_data(path, ("vertex", "face"))
    vertex, face = data.elements.get("vertex"), data.elements.get("face")
    vertices = None if vertex is None else _vertex_columns(vertex, ("x", "y", "z"))
    if vertices is None or face is None:
        raise PlyError(path, "needs 'vertex' (x, y, z) and 'face' (vertex_indices) elements")
    colours = _vertex_columns(vertex, (*_COLOURS, "alpha"), None) \
        if "alpha" in vertex else _vertex_columns(vertex, _COLOURS, None)
    texcoords = next((t for t in (_vertex_columns(vertex, n) for n in _TEXCOORDS)
                      if t is not None), None)
    return Mesh(vertices, _triangles(face, len(vertices), path), str(path),
                normals=_vertex_columns(vertex, _NORMALS), colours=colours,
                texcoords=texcoords)
