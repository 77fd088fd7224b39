"""Visible Surface Discrepancy (VSD) pose error, with a numpy z-buffer depth renderer.

VSD (Hodan et al., ECCVW 2016; BOP, ECCV 2018) compares the object surface visible in the test
image at the estimated and at the ground-truth pose. With depth images ``D_est``, ``D_gt`` of the
model rendered at both poses and the test depth ``D_test``, the visibility masks are

* ``V_gt``: pixels where ``D_gt > 0`` and (``D_test == 0`` or ``D_gt <= D_test + delta``);
* ``V_est``: the same test for ``D_est``, or'ed with ``V_gt & (D_est > 0)`` (an estimate is not
  penalised for being hidden where the ground truth is visible, eq. 14 of the ECCVW paper);

and, with the "step" pixel cost,
``e = 1 - |{p in V_est & V_gt : |D_est(p) - D_gt(p)| < tau}| / |V_est | V_gt|``, in [0, 1].
This follows ``bop_toolkit_lib`` (``pose_error.vsd`` with ``cost_type="step"``, visibility mode
``"bop19"`` of ``visibility.estimate_visib_mask_gt`` / ``estimate_visib_mask_est``): missing test
depth counts as visible, and an empty union gives ``e = 1``. Unlike BOP 2019 the tolerance is not
normalised by the object diameter: ``tau`` and ``delta`` are in mm.

Units: all depths are z-depths in mm (0 = no data), poses ``X_cam = R_m2c @ X + t_m2c`` in mm,
OpenCV camera, integer pixel centres (``template_bank/SCHEMA.md``). bop_toolkit compares
*distances* along the pixel rays (depth times ``sqrt(1 + x^2 + y^2)``); :func:`vsd_error` does the
same when given ``K`` (as :func:`pose_vsd` does) and compares z-depths otherwise.

The T-LESS protocol of the paper (Nguyen et al., CVPR 2022, after Sundermeyer et al.):
``tau = 20 mm``, ``delta = 15 mm``, a pose is correct when ``e < 0.3`` (:func:`vsd_recall`), and
only objects with a visible fraction above 10 % are evaluated.

The depth images are rendered by this module's own numpy rasteriser (:func:`render_depth_mm`),
not by a third-party renderer: same coverage rule as :mod:`matcher.data.silhouette` (a pixel is
covered when its centre lies in the projected triangle, edges included), depth interpolated
perspective-correctly (1/z linear in screen space, exact for planar faces), nearest surface wins.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from template_bank.poses import project, transform

_CHUNK = 1 << 21  # bound on the bounding-box pixels of the triangles rasterised in one pass
_EPS = 1e-9  # edge-function tolerance, as in matcher.data.silhouette


def _as(name: str, a, shape: tuple[int, ...]) -> np.ndarray:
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
    V = np.asarray(vertices_mm, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"vertices_mm: expected shape (N, 3), got {V.shape}")
    F = np.asarray(faces)
    if F.ndim != 2 or F.shape[1] != 3 or (F.size and not np.issubdtype(F.dtype, np.integer)):
        raise ValueError(f"faces: expected integer shape (M, 3), got {F.dtype} {F.shape}")
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise ValueError(f"faces: indices must lie in [0, {len(V)})")
    F = F.astype(np.int64)
    K = _as("K", K, (3, 3))
    R = _as("R_m2c", R_m2c, (3, 3))
    t = _as("t_m2c", np.asarray(t_m2c, dtype=np.float64).reshape(-1), (3,))
    zbuf = np.full(h * w, np.inf)
    X = transform(R, t, V)
    F = F[(X[:, 2][F] > 1e-6).all(axis=1)]
    if len(F):
        tri = project(K, X)[F]  # (M, 3, 2)
        inv_z = 1.0 / X[:, 2][F]  # (M, 3)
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
    zbuf[~np.isfinite(zbuf)] = 0.0
    return zbuf.reshape(h, w)


def _ray_scale(K: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(H, W) factor from z-depth to distance from the camera centre along the pixel ray."""
    v, u = np.mgrid[0:hw[0], 0:hw[1]].astype(np.float64)
    return np.sqrt(((u - K[0, 2]) / K[0, 0]) ** 2 + ((v - K[1, 2]) / K[1, 1]) ** 2 + 1.0)


def vsd_error(depth_est: np.ndarray, depth_gt: np.ndarray, depth_test: np.ndarray,
              delta_mm: float = 15.0, tau_mm: float = 20.0, *,
              K: np.ndarray | None = None) -> float:
    """Visible Surface Discrepancy with the step cost (module docstring), in [0, 1].

    Parameters
    ----------
    depth_est, depth_gt : np.ndarray
        (H, W) z-depth (mm, 0 = no surface) of the model rendered at the estimated and the
        ground-truth pose.
    depth_test : np.ndarray
        (H, W) z-depth of the test image, mm, 0 = missing (counted as visible, BOP 2019).
    delta_mm : float
        Visibility tolerance: a rendered pixel is visible when ``d <= d_test + delta``.
    tau_mm : float
        Misalignment tolerance: a pixel of the intersection matches when ``|d_est - d_gt| < tau``.
    K : np.ndarray, optional
        (3, 3) intrinsics. When given, depths are turned into distances along the pixel rays
        before the comparisons, as bop_toolkit does; otherwise z-depths are compared.

    Returns
    -------
    float
        1 - matching pixels / pixels of the union of the visibility masks; 1.0 when the union is
        empty (bop_toolkit's value).
    """
    d_est = np.asarray(depth_est, dtype=np.float64)
    if d_est.ndim != 2:
        raise ValueError(f"depth_est: expected an (H, W) image, got shape {d_est.shape}")
    d_gt = _as("depth_gt", depth_gt, d_est.shape)
    d_test = _as("depth_test", depth_test, d_est.shape)
    if not (delta_mm >= 0 and tau_mm > 0):
        raise ValueError(f"need delta_mm >= 0 and tau_mm > 0, got {delta_mm}, {tau_mm}")
    if K is not None:
        scale = _ray_scale(_as("K", K, (3, 3)), d_est.shape)
        d_est, d_gt, d_test = d_est * scale, d_gt * scale, d_test * scale
    missing = d_test == 0
    visib_gt = (d_gt > 0) & (missing | (d_gt - d_test <= delta_mm))
    visib_est = (d_est > 0) & (missing | (d_est - d_test <= delta_mm) | visib_gt)
    union = int((visib_gt | visib_est).sum())
    if union == 0:
        return 1.0
    inter = visib_gt & visib_est
    good = int((np.abs(d_est[inter] - d_gt[inter]) < tau_mm).sum())
    return 1.0 - good / union


def vsd_recall(errors: Iterable[float] | np.ndarray, threshold: float = 0.3) -> float:
    """Fraction of VSD errors below ``threshold`` (strictly); 0.0 for no errors, NaN fails."""
    e = np.asarray(errors if isinstance(errors, np.ndarray) else list(errors), dtype=np.float64)
    e = e.ravel()
    return float((e < threshold).mean()) if e.size else 0.0


def pose_vsd(mesh_vertices_mm: np.ndarray, faces: np.ndarray, K: np.ndarray,
             R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray,
             depth_test: np.ndarray, image_hw: tuple[int, int], delta_mm: float = 15.0,
             tau_mm: float = 20.0) -> float:
    """VSD of an estimated pose: renders the model at both poses (:func:`render_depth_mm`) and
    calls :func:`vsd_error` with ``K`` (distances along the rays, as bop_toolkit).

    ``depth_test`` must be an (H, W) z-depth image in mm with ``(H, W) == image_hw``; poses are
    object-to-camera, mm.
    """
    hw = tuple(int(v) for v in image_hw)
    depth_test = np.asarray(depth_test, dtype=np.float64)
    if depth_test.shape != hw:
        raise ValueError(f"depth_test: expected shape {hw} (image_hw), got {depth_test.shape}")
    d_est = render_depth_mm(mesh_vertices_mm, faces, K, R_est, t_est, hw)
    d_gt = render_depth_mm(mesh_vertices_mm, faces, K, R_gt, t_gt, hw)
    return vsd_error(d_est, d_gt, depth_test, delta_mm, tau_mm, K=K)
