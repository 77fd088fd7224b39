"""Mesh measurements and crop checks in numpy (no bpy): diameter, fit of the object in a view."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from template_bank.poses import project, transform
from template_bank.sphere import icosphere


def diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (same unit as ``vertices``, (N, 3)).

    Exact for the extreme vertices along the 642 directions of a level-3 icosphere (the two
    ends of the true diameter are extreme along its own direction, so the error is below
    1 - cos(4 deg) = 0.25 %, and in practice nil); pairs among them are compared exactly.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if len(v) < 2:
        return 0.0
    dirs = icosphere(3)
    proj = v @ dirs.T
    idx = np.unique(np.concatenate([proj.argmax(axis=0), proj.argmin(axis=0)]))
    ext = v[idx]
    d2 = ((ext[:, None, :] - ext[None, :, :]) ** 2).sum(-1)
    return float(np.sqrt(d2.max()))


@dataclass(frozen=True)
class FitReport:
    """How an object sits in the images of a set of views.

    ``outside_fraction`` (N,): fraction of vertices projecting outside the image per view;
    ``overflow_px`` (N,): how far (px) the projected vertices reach beyond the image border
    (0 when inside); ``behind`` (N,): whether any vertex is at or behind the camera plane;
    ``origin_off`` (N,): whether the object origin projects outside the projected vertices'
    bounding box (+2 px), which the bank validator refuses (the origin must be on the object).
    """

    outside_fraction: np.ndarray
    overflow_px: np.ndarray
    behind: np.ndarray
    origin_off: np.ndarray


def check_fit(vertices_mm: np.ndarray, R_m2c: np.ndarray, t_m2c: np.ndarray, K: np.ndarray,
              width: int, height: int, max_vertices: int = 4000) -> FitReport:
    """Project (a subsample of) the mesh into every view: (N, 3, 3) R, (N, 3) t mm, K px."""
    v = np.asarray(vertices_mm, dtype=np.float64)
    if len(v) > max_vertices:
        v = v[np.linspace(0, len(v) - 1, max_vertices).astype(np.int64)]
    R = np.asarray(R_m2c).reshape(-1, 3, 3)
    t = np.asarray(t_m2c).reshape(-1, 3)
    outside = np.zeros(len(R))
    overflow = np.zeros(len(R))
    behind = np.zeros(len(R), bool)
    origin_off = np.zeros(len(R), bool)
    for i in range(len(R)):
        X = transform(R[i], t[i], v)
        behind[i] = bool((X[:, 2] <= 1e-6).any())
        uv = project(K, X[X[:, 2] > 1e-6])
        lo = np.maximum(-0.5 - uv, 0.0)
        hi = np.maximum(uv - [width - 0.5, height - 0.5], 0.0)
        over = np.maximum(lo, hi).max(axis=1) if len(uv) else np.zeros(0)
        outside[i] = float((over > 0).mean()) if len(uv) else 1.0
        overflow[i] = float(over.max(initial=0.0))
        if len(uv) and t[i, 2] > 0:
            o = project(K, t[i][None])[0]
            origin_off[i] = bool((o < uv.min(axis=0) - 2).any() or (o > uv.max(axis=0) + 2).any())
    return FitReport(outside, overflow, behind, origin_off)


def geometry_digest(vertices: np.ndarray, faces: np.ndarray) -> str:
    """sha256 of a generated mesh (vertices rounded to 1e-6 scene units, faces as int32)."""
    h = hashlib.sha256()
    h.update(np.round(np.asarray(vertices, np.float64), 6).astype("<f8").tobytes())
    h.update(np.asarray(faces, "<i4").tobytes())
    return h.hexdigest()
