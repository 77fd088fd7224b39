"""The project's numpy rasteriser: depth and silhouette of a triangle mesh at a pose.

One rasteriser for the matcher (query masks where a BOP dataset has none, VSD depth images).
Coverage rule: a pixel is covered when its centre (integer coordinates, OpenCV / BOP convention,
``template_bank/SCHEMA.md``) lies in the projected triangle, edges included; depth is
interpolated perspective-correctly (1/z linear in screen space, exact for planar faces), the
nearest surface wins. Triangles with a vertex behind the camera (z <= 1e-6 mm) and degenerate
projected triangles (zero area) are skipped.
"""

from __future__ import annotations

import numpy as np

from posekit.geometry.poses import project, transform

_CHUNK = 1 << 21  # bound on the bounding-box pixels of the triangles rasterised in one pass
_EPS = 1e-9  # edge-function tolerance (pixel centres on an edge are covered)


def as_float(name: str, a, shape: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    return a


def _expand(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For counts (n,): the owner index and the rank within its owner of each of sum(counts)."""
    owner = np.repeat(np.arange(len(counts)), counts)
    return owner, np.arange(len(owner)) - (np.cumsum(counts) - counts)[owner]


def _candidates(tri: np.ndarray, x0: np.ndarray, y0: np.ndarray, nx: np.ndarray,
                ny: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(triangle, u, v) of the pixel centres near each triangle's row spans (scanline).

    Each row of a triangle's box is cut by its edges; the span, widened by one pixel each side
    against rounding, holds every centre the exact edge test of :func:`_rasterise` accepts.
    """
    t_row, rank = _expand(ny)
    v = y0[t_row] + rank
    T = tri[t_row]  # (r, 3, 2)
    xmin, xmax = np.full(len(v), np.inf), np.full(len(v), -np.inf)
    for p, q in ((0, 1), (1, 2), (2, 0)):
        P, Q = T[:, p], T[:, q]
        dy = Q[:, 1] - P[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (v - P[:, 1]) / dy
        ok = (dy != 0) & (s >= -1e-9) & (s <= 1 + 1e-9)  # a horizontal edge: its neighbours
        x = P[:, 0] + np.clip(s, 0.0, 1.0) * (Q[:, 0] - P[:, 0])
        xmin = np.where(ok, np.minimum(xmin, x), xmin)
        xmax = np.where(ok, np.maximum(xmax, x), xmax)
    hit = np.isfinite(xmin)  # no hit: the span [0, -1] is empty
    lo = np.maximum(np.ceil(np.where(hit, xmin, 1.0)).astype(np.int64) - 1, x0[t_row])
    hi = np.floor(np.where(hit, xmax, -2.0)).astype(np.int64) + 1
    hi = np.minimum(hi, x0[t_row] + nx[t_row] - 1)
    row, rank = _expand(np.maximum(hi - lo + 1, 0))
    return t_row[row], lo[row] + rank, v[row]


def _rasterise(tri: np.ndarray, inv_z: np.ndarray, px: np.ndarray,
               py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mask of the centres (px, py) inside their triangles tri (k, 3, 2), and depth there."""
    fx, fy = px.astype(np.float64), py.astype(np.float64)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]

    def edge(p, q):  # twice the signed area of (p, q, pixel); the weight of the third vertex
        dx, dy = q[:, 0] - p[:, 0], q[:, 1] - p[:, 1]
        return dx * (fy - p[:, 1]) - dy * (fx - p[:, 0])

    w_a, w_b, w_c = edge(b, c), edge(c, a), edge(a, b)
    inside = (((w_a >= -_EPS) & (w_b >= -_EPS) & (w_c >= -_EPS))
              | ((w_a <= _EPS) & (w_b <= _EPS) & (w_c <= _EPS)))
    iz = inv_z[inside]
    w_b, w_c = w_b[inside], w_c[inside]
    area = w_a[inside] + w_b + w_c
    # 1/z at the pixel: iz_a + l_b (iz_b - iz_a) + l_c (iz_c - iz_a), exact for equal depths
    inv = iz[:, 0] + (w_b * (iz[:, 1] - iz[:, 0]) + w_c * (iz[:, 2] - iz[:, 0])) / area
    return inside, 1.0 / inv


def _mesh_arrays(vertices_mm, faces) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) float64 and faces (M, 3) int64, checked (shapes, index range)."""
    V = np.asarray(vertices_mm, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"vertices_mm: expected shape (N, 3), got {V.shape}")
    F = np.asarray(faces)
    if F.ndim != 2 or F.shape[1] != 3 or (F.size and not np.issubdtype(F.dtype, np.integer)):
        raise ValueError(f"faces: expected integer shape (M, 3), got {F.dtype} {F.shape}")
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise ValueError(f"faces: indices must lie in [0, {len(V)})")
    return V, F.astype(np.int64)


def _zbuffer_faces(zbuf: np.ndarray, tri: np.ndarray, inv_z: np.ndarray, h: int, w: int) -> None:
    """Rasterise the projected triangles ``tri`` (M, 3, 2), 1/z ``inv_z`` (M, 3), into the
    flat z-buffer ``zbuf`` (h * w), in passes of at most about ``_CHUNK`` box pixels."""
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    x0 = np.maximum(np.ceil(lo[:, 0]), 0).astype(np.int64)
    y0 = np.maximum(np.ceil(lo[:, 1]), 0).astype(np.int64)
    nx = np.minimum(np.floor(hi[:, 0]), w - 1).astype(np.int64) - x0 + 1
    ny = np.minimum(np.floor(hi[:, 1]), h - 1).astype(np.int64) - y0 + 1
    d1, d2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    keep = (nx > 0) & (ny > 0) & (np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) > 1e-12)
    j = np.flatnonzero(keep)
    ends = np.cumsum(nx[j] * ny[j])
    cuts = np.searchsorted(ends, np.arange(_CHUNK, ends[-1] if len(j) else 0, _CHUNK))
    for sel in np.split(j, cuts):
        t_c, px, py = _candidates(tri[sel], x0[sel], y0[sel], nx[sel], ny[sel])
        inside, z = _rasterise(tri[sel][t_c], inv_z[sel][t_c], px, py)
        np.minimum.at(zbuf, py[inside] * w + px[inside], z)


def render_depth_mm(vertices_mm: np.ndarray, faces: np.ndarray, K: np.ndarray,
                    R_m2c: np.ndarray, t_m2c: np.ndarray,
                    image_hw: tuple[int, int]) -> np.ndarray:
    """Z-depth image of a mesh seen by a pinhole camera (z-buffer, nearest surface wins).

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
        (H, W) float64 z-depth in mm at the pixel centres covered by the mesh, 0 elsewhere.
        Triangles with a vertex behind the camera (z <= 1e-6 mm) and degenerate projected
        triangles (zero area) are skipped.
    """
    h, w = (int(v) for v in image_hw)
    if h <= 0 or w <= 0:
        raise ValueError(f"image_hw: expected positive (height, width), got {tuple(image_hw)}")
    V, F = _mesh_arrays(vertices_mm, faces)
    K = as_float("K", K, (3, 3))
    R = as_float("R_m2c", R_m2c, (3, 3))
    t = as_float("t_m2c", np.asarray(t_m2c, dtype=np.float64).reshape(-1), (3,))
    zbuf = np.full(h * w, np.inf)
    X = transform(R, t, V)
    F = F[(X[:, 2][F] > 1e-6).all(axis=1)]
    if len(F):
        _zbuffer_faces(zbuf, project(K, X)[F], 1.0 / X[:, 2][F], h, w)
    zbuf[~np.isfinite(zbuf)] = 0.0
    return zbuf.reshape(h, w)


def render_silhouette(vertices_mm: np.ndarray, faces: np.ndarray, K: np.ndarray,
                      R_m2c: np.ndarray, t_m2c: np.ndarray,
                      image_hw: tuple[int, int]) -> np.ndarray:
    """(H, W) uint8 silhouette (amodal mask), 1 where :func:`render_depth_mm` covers a pixel."""
    return (render_depth_mm(vertices_mm, faces, K, R_m2c, t_m2c, image_hw) > 0).astype(np.uint8)
