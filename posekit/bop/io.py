"""BOP file I/O in numpy: JSON files, ``models_info.json`` and the PLY object models.

Used by both sides (``matcher`` reads BOP datasets, ``blender_templates`` reads models_info
next to the meshes it renders); errors are :class:`BopFormatError` / :class:`PlyError`, whose
messages name the file.

BOP ships its CAD models as PLY files (``models/obj_000006.ply``): vertex positions ``x y z`` in
millimetres, optional normals and colours, and triangle faces ``vertex_indices``.
:func:`read_ply` (from :mod:`posekit.bop.ply`, the project's one PLY parser) reads them.
"""

from __future__ import annotations

import json
from pathlib import Path

from posekit.bop.ply import Mesh, PlyError, read_ply
from posekit.geometry.symmetry import SYMMETRY_KEYS, symmetry_problem

__all__ = ["BopFormatError", "Mesh", "PlyError", "int_keys", "read_json", "read_models_info",
           "read_ply"]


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
