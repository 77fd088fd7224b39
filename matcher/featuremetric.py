"""Featuremetric pose refinement: the pose under which the templates' local features, lifted to
3D, best agree with the query's feature map (after FoundPose's last stage; no rendering).

    from matcher.featuremetric import align
    R, t, before, after = align(qmap, K, R0, t0, feats, X_m, stride, cfg)

``qmap``: (C, h, w) float32 unit-norm query features on a grid of ``stride`` px (the refiner's
``level``); ``K`` (3, 3) px of the query crop; ``R0`` (3, 3), ``t0`` (3,) mm: the start pose,
object to crop camera (OpenCV); ``feats`` (P, C) unit-norm template features at the 3D points
``X_m`` (P, 3) mm of the object frame (``Refiner._template``'s).

The cost is the mean Cauchy loss ``log(1 + |r|^2 / (2 robust))`` of the residuals
``r = n_q - f_t``, where ``n_q`` is the query's map sampled bilinearly at the point's projection
and normalised (both unit vectors: ``|r|^2 = 2 (1 - cos)``). Occluded or mismatched points cost
at most ``log(1 + 2 / robust)`` and pull little. Levenberg-Marquardt (iteratively re-weighted
Gauss-Newton, Marquardt's diagonal damping, a step kept only when the cost falls) moves the pose
by a rotation about the object's origin (camera axes), an image-plane translation (px at the
object's depth) and, with ``depth``, the distance along the ray to the object's origin (the
box's depth is only the start). At most ``max_points`` points, evenly spread, are aligned.

Deviation from FoundPose: its featuremetric stage renders the object at the current pose and
aligns DINOv2 patch features; here the nearest templates' own points and the trunk's stride-4
map stand in for the render.
"""

from __future__ import annotations

import numpy as np

from posekit.config_merge import merge_config
from posekit.geometry.pose_error import rotation_vector_matrix

DEFAULTS: dict = {
    "iterations": 15,  # Levenberg-Marquardt steps at most (each accepted only if the cost falls)
    "robust": 0.5,  # Cauchy scale of the dissimilarity 1 - cos (in [0, 2])
    "depth": False,  # True: the depth along the ray to the object's origin moves too
    "max_points": 600,  # points aligned at most (evenly spread when there are more)
}


def _sample(q: np.ndarray, uv: np.ndarray, stride: int):
    """Bilinear features (P, C) at pixels ``uv`` (P, 2) of the channels-last map ``q``
    (h, w, C; contiguous, so that each corner is one gather) and their derivatives (P, C, 2)
    per px; points outside the grid get zeros (and ``inside`` False)."""
    h, w, _ = q.shape
    x = (uv[:, 0] + 0.5) / stride - 0.5  # cell coordinates: cell j's centre is x = j
    y = (uv[:, 1] + 0.5) / stride - 0.5
    inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    x0 = np.clip(np.floor(x), 0, w - 2).astype(int)
    y0 = np.clip(np.floor(y), 0, h - 2).astype(int)
    ax, ay = (x - x0)[:, None], (y - y0)[:, None]
    f00, f01, f10, f11 = q[y0, x0], q[y0, x0 + 1], q[y0 + 1, x0], q[y0 + 1, x0 + 1]
    top, bot = f00 + ax * (f01 - f00), f10 + ax * (f11 - f10)
    f = top + ay * (bot - top)
    d = np.stack([((1 - ay) * (f01 - f00) + ay * (f11 - f10)) / stride, (bot - top) / stride],
                 -1)
    f[~inside] = 0
    d[~inside] = 0
    return f, d, inside


def align(qmap: np.ndarray, K: np.ndarray, R0: np.ndarray, t0: np.ndarray,
             feats: np.ndarray, X_m: np.ndarray, stride: int, cfg: dict | None = None
             ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(R (3, 3), t (3,) mm, cost before, cost after): see the module's docstring."""
    cfg = merge_config(DEFAULTS, cfg, "featuremetric config")
    K = np.asarray(K, np.float64)
    R, t = np.asarray(R0, np.float64), np.asarray(t0, np.float64).reshape(3)
    F = np.asarray(feats, np.float64)
    X = np.asarray(X_m, np.float64)
    if len(X) > int(cfg["max_points"]):  # evenly spread over the templates' cells
        keep = np.linspace(0, len(X) - 1, int(cfg["max_points"])).round().astype(int)
        F, X = F[keep], X[keep]
    scale = 2.0 * float(cfg["robust"])  # Cauchy on |r|^2 = 2 dissim
    q = np.ascontiguousarray(np.moveaxis(np.asarray(qmap, np.float64), 0, -1))  # (h, w, C)
    return _lm(q, K, R, t, F, X, stride, scale, bool(cfg["depth"]), int(cfg["iterations"]))


def _lm(q, K, R, t, F, X, stride: int, scale: float, depth: bool, iterations: int):
    """Levenberg-Marquardt from (R, t) on the (h, w, C) map ``q``: (R, t, cost before, cost
    after)."""
    def evaluate(R, t):
        Y = X @ R.T
        Xc = Y + t
        z = np.maximum(Xc[:, 2], 1e-6)
        uv = np.stack([K[0, 0] * Xc[:, 0] / z + K[0, 2], K[1, 1] * Xc[:, 1] / z + K[1, 2]], 1)
        f, df, inside = _sample(q, uv, stride)
        norm = np.linalg.norm(f, axis=1)
        n = f / np.maximum(norm, 1e-9)[:, None]
        r = n - F
        s = (r * r).sum(1)
        s[~inside] = 2.0
        cost = float(np.log1p(s / scale).mean())
        return cost, (Y, Xc, z, f, df, norm, n, r, s, inside)

    lam = 1e-3
    cost, parts = evaluate(R, t)
    first = cost
    for _ in range(iterations):
        Y, Xc, z, f, df, norm, n, r, s, inside = parts
        wgt = np.where(inside, 1.0 / (1.0 + s / scale), 0.0)
        # d n / d uv = (I - n n^T) / |f| df: its Gram matrix G (P, 2, 2) and its product with
        # r, without forming the (P, C, 2) Jacobian; element-wise (the matrices are tiny)
        dx, dy = df[:, :, 0], df[:, :, 1]
        inv = 1.0 / np.maximum(norm, 1e-9)
        nx, ny, nr = (dx * n).sum(1), (dy * n).sum(1), (n * r).sum(1)
        g00 = ((dx * dx).sum(1) - nx * nx) * inv ** 2
        g01 = ((dx * dy).sum(1) - nx * ny) * inv ** 2
        g11 = ((dy * dy).sum(1) - ny * ny) * inv ** 2
        jr = np.stack([((dx * r).sum(1) - nx * nr) * inv, ((dy * r).sum(1) - ny * nr) * inv])
        # d uv / d step (2, npar, P): projection after d Xc (rotation about the origin: the
        # columns e_k x Y; image-plane px at the object's depth; relative depth along t)
        fx, fy = K[0, 0], K[1, 1]
        au, bu = fx / z, -fx * Xc[:, 0] / z ** 2  # du = au dX + bu dZ
        av, bv = fy / z, -fy * Xc[:, 1] / z ** 2  # dv = av dY + bv dZ
        Yx, Yy, Yz = Y[:, 0], Y[:, 1], Y[:, 2]
        zero = np.zeros(len(X))
        cols = [(zero, -Yz, Yy), (Yz, zero, -Yx), (-Yy, Yx, zero),
                (np.full(len(X), t[2] / fx), zero, zero), (zero, np.full(len(X), t[2] / fy), zero)]
        if depth:
            cols.append(tuple(np.full(len(X), c) for c in t))
        Au = np.stack([au * c[0] + bu * c[2] for c in cols])  # (npar, P)
        Av = np.stack([av * c[1] + bv * c[2] for c in cols])
        GAu, GAv = g00 * Au + g01 * Av, g01 * Au + g11 * Av
        H = (Au * wgt) @ GAu.T + (Av * wgt) @ GAv.T
        g = (Au * wgt) @ jr[0] + (Av * wgt) @ jr[1]
        improved, step = False, np.zeros(len(cols))
        for _ in range(6):
            try:
                step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), g)
            except np.linalg.LinAlgError:
                break
            R1 = rotation_vector_matrix(step[:3]) @ R
            t1 = t + np.array([step[3] * t[2] / K[0, 0], step[4] * t[2] / K[1, 1], 0.0])
            if depth:
                t1 = t1 + step[5] * t
            c1, p1 = evaluate(R1, t1)
            if c1 < cost:
                R, t, cost, parts, lam = R1, t1, c1, p1, max(lam / 10, 1e-6)
                improved = True
                break
            lam *= 10
        small = np.abs(step[:3]).max() < 2e-4 and np.abs(step[3:5]).max() < 0.01 and \
            (not depth or abs(step[5]) < 1e-4)  # 0.01 deg, 0.01 px, 0.01 % of the depth
        if not improved or small:
            break
    return R, t, first, cost
