"""Silhouette (amodal mask) of a triangle mesh at a pose, rasterised in numpy.

Used where a BOP dataset lacks the full masks (``mask/``) but has the CAD model, and to check
that a stored crop's ``K`` and pose reproduce its mask (what a renderer will need). A pixel is
inside when its centre (integer coordinates, OpenCV / BOP convention) lies in a projected
triangle, edges included. Triangles with a vertex behind the camera are skipped.
"""

from __future__ import annotations

import numpy as np

from template_bank.poses import project, transform

_SMALL = 4  # triangles whose pixel-centre box is at most 4 x 4 are rasterised together


def _inside(tri: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Pixel centres (px, py) inside triangles ``tri`` (..., 3, 2), either winding."""
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]

    def edge(p, q):
        dx, dy = q[..., 0] - p[..., 0], q[..., 1] - p[..., 1]
        return dx * (py - p[..., 1]) - dy * (px - p[..., 0])

    w0, w1, w2 = edge(a, b), edge(b, c), edge(c, a)
    eps = 1e-9
    return (((w0 >= -eps) & (w1 >= -eps) & (w2 >= -eps))
            | ((w0 <= eps) & (w1 <= eps) & (w2 <= eps)))


def _fill_small(mask: np.ndarray, tri: np.ndarray, x0: np.ndarray, y0: np.ndarray,
                nx: np.ndarray, ny: np.ndarray) -> None:
    for dy in range(_SMALL):
        for dx in range(_SMALL):
            sel = (dx < nx) & (dy < ny)
            if not sel.any():
                continue
            px, py = x0[sel] + dx, y0[sel] + dy
            hit = _inside(tri[sel], px.astype(np.float64), py.astype(np.float64))
            mask[py[hit], px[hit]] = 1


def _fill_large(mask: np.ndarray, tri: np.ndarray, x0: np.ndarray, y0: np.ndarray,
                nx: np.ndarray, ny: np.ndarray) -> None:
    for i in range(len(tri)):
        ys, xs = np.mgrid[y0[i]:y0[i] + ny[i], x0[i]:x0[i] + nx[i]]
        hit = _inside(tri[i][None, None], xs.astype(np.float64), ys.astype(np.float64))
        mask[ys[hit], xs[hit]] = 1


def render_silhouette(vertices_mm: np.ndarray, faces: np.ndarray, K: np.ndarray,
                      R_m2c: np.ndarray, t_m2c: np.ndarray,
                      image_hw: tuple[int, int]) -> np.ndarray:
    """Binary silhouette of a mesh seen by a pinhole camera.

    Parameters
    ----------
    vertices_mm : np.ndarray
        (N, 3) float64 model vertices, mm.
    faces : np.ndarray
        (M, 3) int triangle vertex indices.
    K : np.ndarray
        (3, 3) intrinsics of the image, px (integer pixel centres).
    R_m2c, t_m2c : np.ndarray
        (3, 3) rotation and (3,) translation (mm), object to OpenCV camera.
    image_hw : tuple of int
        (height, width) of the image.

    Returns
    -------
    np.ndarray
        (H, W) uint8 mask, 1 where a pixel centre is covered by the projected mesh.
    """
    h, w = (int(v) for v in image_hw)
    mask = np.zeros((h, w), np.uint8)
    X = transform(R_m2c, t_m2c, vertices_mm)
    tri_z = X[:, 2][faces]
    faces = faces[(tri_z > 1e-6).all(axis=1)]
    if not len(faces):
        return mask
    tri = project(K, X)[faces]  # (M, 3, 2)
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    x0 = np.maximum(np.ceil(lo[:, 0]), 0).astype(np.int64)
    y0 = np.maximum(np.ceil(lo[:, 1]), 0).astype(np.int64)
    x1 = np.minimum(np.floor(hi[:, 0]), w - 1).astype(np.int64)
    y1 = np.minimum(np.floor(hi[:, 1]), h - 1).astype(np.int64)
    nx, ny = x1 - x0 + 1, y1 - y0 + 1
    keep = (nx > 0) & (ny > 0)
    small = keep & (nx <= _SMALL) & (ny <= _SMALL)
    large = keep & ~small
    _fill_small(mask, tri[small], x0[small], y0[small], nx[small], ny[small])
    _fill_large(mask, tri[large], x0[large], y0[large], nx[large], ny[large])
    return mask
