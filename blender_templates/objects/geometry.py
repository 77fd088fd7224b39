"""Mesh measurements and crop checks in numpy (no bpy): diameter, fit of the object in a view."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from posekit.geometry.sphere import icosphere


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
              width: int, height: int, max_vertices: int = 4000,
              chunk_views: int = 128) -> FitReport:
    """Project (a subsample of) the mesh into every view: (N, 3, 3) R, (N, 3) t mm, K px.

    Vectorized over ``chunk_views`` views at a time (about 1 s for the 21672 templates of the
    tless preset at 4000 vertices)."""
    v = np.asarray(vertices_mm, dtype=np.float64)
    if len(v) > max_vertices:
        v = v[np.linspace(0, len(v) - 1, max_vertices).astype(np.int64)]
    R = np.asarray(R_m2c, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(t_m2c, dtype=np.float64).reshape(-1, 3)
    K = np.asarray(K, dtype=np.float64)
    parts = [_fit_chunk(v, R[s:s + chunk_views], t[s:s + chunk_views], K, width, height)
             for s in range(0, len(R), chunk_views)]
    if not parts:
        return FitReport(np.zeros(0), np.zeros(0), np.zeros(0, bool), np.zeros(0, bool))
    return FitReport(*(np.concatenate(p) for p in zip(*parts, strict=True)))


def _fit_chunk(v, R, t, K, width, height) -> tuple[np.ndarray, ...]:
    """(outside_fraction, overflow_px, behind, origin_off) of the views R (n, 3, 3), t (n, 3)."""
    P, q = K @ R, t @ K.T  # K's last row is (0, 0, 1): the third coordinate stays z (mm)
    uvw = v @ P.transpose(0, 2, 1) + q[:, None, :]  # (n, V, 3): (u z, v z, z)
    z = uvw[..., 2]
    front = z > 1e-6
    inv = 1.0 / np.where(front, z, 1.0)
    u, w = uvw[..., 0] * inv, uvw[..., 1] * inv  # (n, V) px
    over = np.maximum(np.maximum(-0.5 - u, u - (width - 0.5)),
                      np.maximum(-0.5 - w, w - (height - 0.5)))
    over = np.where(front, np.maximum(over, 0.0), 0.0)  # px beyond the border (0: inside)
    n_front = front.sum(axis=1)
    outside = np.where(n_front > 0, (over > 0).sum(axis=1) / np.maximum(n_front, 1), 1.0)
    box = [np.where(front, c, fill).min(axis=1) if fill > 0 else
           np.where(front, c, fill).max(axis=1)
           for c in (u, w) for fill in (np.inf, -np.inf)]  # u min, u max, v min, v max
    o = q[:, :2] / np.where(q[:, 2] > 0, q[:, 2], 1.0)[:, None]  # the origin, px
    off = ((o[:, 0] < box[0] - 2) | (o[:, 0] > box[1] + 2) | (o[:, 1] < box[2] - 2)
           | (o[:, 1] > box[3] + 2)) & (n_front > 0) & (t[:, 2] > 0)
    return outside, over.max(axis=1), ~front.all(axis=1), off


def geometry_digest(vertices: np.ndarray, faces: np.ndarray) -> str:
    """sha256 of a generated mesh (vertices rounded to 1e-6 scene units, faces as int32)."""
    h = hashlib.sha256()
    h.update(np.round(np.asarray(vertices, np.float64), 6).astype("<f8").tobytes())
    h.update(np.asarray(faces, "<i4").tobytes())
    return h.hexdigest()
