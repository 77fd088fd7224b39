"""Built-in objects generated inside Blender (``--models builtin:NAME``): no files needed.

* ``suzanne``: Blender's monkey head (507 vertices, smooth shading), scaled to 160 mm across,
  +z up, facing -y, with procedural vertex colours (a position-dependent palette with bands) so
  that its views are not uniform. Not symmetric.
* ``torus``: a torus (outer diameter 140 mm, tube 40 mm) coloured by height only, hence
  symmetric about its z axis (``symmetries_continuous`` axis z).
"""

from __future__ import annotations

import bpy
import numpy as np

from . import procedural
from .geometry import geometry_digest
from .procedural import COLOUR_ATTRIBUTE

_SUZANNE_SIZE_M = 0.16  # bounding-box width of the monkey
_TORUS = {"major_radius": 0.05, "minor_radius": 0.02}


def _colours_suzanne(v: np.ndarray) -> np.ndarray:
    lo, hi = v.min(axis=0), v.max(axis=0)
    p = (v - lo) / np.maximum(hi - lo, 1e-9)
    rgb = np.stack([0.15 + 0.7 * p[:, 0], 0.2 + 0.5 * (1 - p[:, 1]), 0.15 + 0.7 * p[:, 2]], 1)
    stripes = 0.85 + 0.15 * np.sign(np.sin(p[:, 2] * 12.0))  # bands make in-plane angle visible
    return rgb * stripes[:, None]


def _colours_torus(v: np.ndarray) -> np.ndarray:
    z = (v[:, 2] - v[:, 2].min()) / max(np.ptp(v[:, 2]), 1e-9)
    return np.stack([0.6 * z + 0.2, 0.3 + 0.2 * z, 0.7 - 0.5 * z], 1)


def _add_colours(mesh, rgb: np.ndarray) -> None:
    attr = mesh.color_attributes.new(COLOUR_ATTRIBUTE, "FLOAT_COLOR", "POINT")
    rgba = np.concatenate([rgb, np.ones((len(rgb), 1))], 1).astype(np.float32)
    attr.data.foreach_set("color", rgba.ravel())
    mesh.color_attributes.active_color = attr


def create(name: str, scene):
    """Create the built-in object ``name`` at the origin; returns (object, sha256 of geometry)."""
    if name.startswith("proc:"):  # procedural training shapes (procedural.py)
        return procedural.create(name, scene)
    if name == "suzanne":
        bpy.ops.mesh.primitive_monkey_add(size=2.0, location=(0, 0, 0))
    elif name == "torus":
        bpy.ops.mesh.primitive_torus_add(location=(0, 0, 0), major_segments=64,
                                         minor_segments=24, **_TORUS)
    else:
        raise ValueError(f"unknown built-in object {name!r}")
    obj = bpy.context.active_object
    mesh = obj.data
    co = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    v = co.reshape(-1, 3).astype(np.float64)
    if name == "suzanne":
        v = v * (_SUZANNE_SIZE_M / np.ptp(v[:, 0]))
    # Built in metres; load_object treats built-ins as mm "files" and scales them back.
    mesh.vertices.foreach_set("co", (v * 1000.0).astype(np.float32).ravel())
    mesh.update()
    _add_colours(mesh, _colours_suzanne(v) if name == "suzanne" else _colours_torus(v))
    faces = np.concatenate([np.asarray(p.vertices, np.int64) for p in mesh.polygons])
    return obj, geometry_digest(v * 1000.0, faces)


def symmetry(name: str | None) -> dict:
    """BOP-style symmetry of a built-in object ({} for none)."""
    if name == "torus":
        return {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    return {}
