"""Featuremetric pose refinement: the pose under which the templates' local features, lifted to
3D, best agree with the query's feature map (after FoundPose's last stage; no rendering).

    from matcher.featuremetric import align
    R, t, before, after = align(qmap, K, R0, t0, feats, X_m, stride, cfg)

``qmap``: (C, h, w) float32 unit-norm query features on a grid of ``stride`` px (the refiner's
``level``); ``K`` (3, 3) px of the query crop; ``R0`` (3, 3), ``t0`` (3,) mm: the start pose,
object to crop camera (OpenCV); ``feats`` (P, C) unit-norm template features at the 3D points
``X_m`` (P, 3) mm of the object frame (``Refiner._template``'s). The cost is the mean of a
Cauchy loss of the dissimilarity ``1 - cos`` between each point's feature and the query's
features bilinearly sampled at its projection: occluded or mismatched points cost at most
about ``log(1 + 2 / robust)`` and pull little. The pose is moved by a rotation about the
object's origin (deg, camera axes) and an image-plane translation (px at the object's depth;
the depth itself stays, as the refiner's ``depth="box"``), by Adam for ``iterations`` steps;
the lowest-cost iterate is returned with the costs before and after.

Deviation from FoundPose: its featuremetric stage renders the object at the current pose and
aligns DINOv2 patch features; here the templates' own points and the trunk's stride-4 map
stand in for the render, and the optimiser is Adam on a fixed budget, not Levenberg-Marquardt.
"""

from __future__ import annotations

import numpy as np

DEFAULTS: dict = {
    "iterations": 15,  # Levenberg-Marquardt steps at most (each accepted only if the cost falls)
    "robust": 0.5,  # Cauchy scale of the dissimilarity 1 - cos (in [0, 2])
    "depth": False,  # True: the depth along the ray to the object's origin moves too
}


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the axis-angle vector ``w`` (rad)."""
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * (Kx @ Kx)


def _skew(v: np.ndarray) -> np.ndarray:
    """(N, 3, 3) cross-product matrices of (N, 3) vectors."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1), np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], 1)


def _sample(qmap: np.ndarray, uv: np.ndarray, stride: int):
    """Bilinear features (P, C) at pixels ``uv`` (P, 2) and their derivatives (P, C, 2) per px;
    points outside the grid get zeros (and ``inside`` False)."""
    C, h, w = qmap.shape
    x = (uv[:, 0] + 0.5) / stride - 0.5  # cell coordinates: cell j's centre is x = j
    y = (uv[:, 1] + 0.5) / stride - 0.5
    inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    x0 = np.clip(np.floor(x), 0, w - 2).astype(int)
    y0 = np.clip(np.floor(y), 0, h - 2).astype(int)
    ax, ay = (x - x0)[:, None], (y - y0)[:, None]
    f00, f01 = qmap[:, y0, x0].T, qmap[:, y0, x0 + 1].T
    f10, f11 = qmap[:, y0 + 1, x0].T, qmap[:, y0 + 1, x0 + 1].T
    top, bot = f00 + ax * (f01 - f00), f10 + ax * (f11 - f10)
    f = top + ay * (bot - top)
    dfx = ((1 - ay) * (f01 - f00) + ay * (f11 - f10)) / stride
    dfy = (bot - top) / stride
    f[~inside] = 0
    d = np.stack([dfx, dfy], -1)
    d[~inside] = 0
    return f, d, inside


def align(qmap: np.ndarray, K: np.ndarray, R0: np.ndarray, t0: np.ndarray,
             feats: np.ndarray, X_m: np.ndarray, stride: int, cfg: dict | None = None
             ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(R (3, 3), t (3,) mm, cost before, cost after): see the module's docstring."""
    cfg = {**DEFAULTS, **(cfg or {})}
    K = np.asarray(K, np.float64)
    R, t = np.asarray(R0, np.float64), np.asarray(t0, np.float64).reshape(3)
    F = np.asarray(feats, np.float64)
    X = np.asarray(X_m, np.float64)
    q = np.asarray(qmap, np.float64)
    scale = 2.0 * float(cfg["robust"])  # Cauchy on |r|^2 = 2 dissim
    depth = bool(cfg.get("depth", False))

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
    for _ in range(int(cfg["iterations"])):
        Y, Xc, z, f, df, norm, n, r, s, inside = parts
        wgt = np.where(inside, 1.0 / (1.0 + s / scale), 0.0)
        # d n / d uv = (I - n n^T) / |f| df: its Gram matrix and its product with r, without
        # forming the (P, C, 2) Jacobian
        dfT = df.transpose(0, 2, 1)  # (P, 2, C)
        dn = dfT @ n[:, :, None]  # (P, 2, 1)
        inv = 1.0 / np.maximum(norm, 1e-9)
        G = (dfT @ df - dn @ dn.transpose(0, 2, 1)) * (inv ** 2)[:, None, None]  # (P, 2, 2)
        Jr = ((dfT @ r[:, :, None])[:, :, 0] - dn[:, :, 0] * (n * r).sum(1)[:, None]) * \
            inv[:, None]  # (P, 2)
        Juv = np.zeros((len(X), 2, 3))
        Juv[:, 0, 0] = K[0, 0] / z
        Juv[:, 1, 1] = K[1, 1] / z
        Juv[:, 0, 2] = -K[0, 0] * Xc[:, 0] / z ** 2
        Juv[:, 1, 2] = -K[1, 1] * Xc[:, 1] / z ** 2
        npar = 6 if depth else 5
        JX = np.zeros((len(X), 3, npar))
        JX[:, :, :3] = -_skew(Y)  # rotation (rad) about the object's origin, camera axes
        JX[:, 0, 3] = t[2] / K[0, 0]  # image-plane px at the object's depth
        JX[:, 1, 4] = t[2] / K[1, 1]
        if depth:
            JX[:, :, 5] = t  # relative depth along the ray to the origin
        A = Juv @ JX  # (P, 2, npar): d uv / d step
        Aw = A * wgt[:, None, None]
        H = Aw.reshape(-1, npar).T @ (G @ A).reshape(-1, npar)
        g = Aw.reshape(-1, npar).T @ Jr.reshape(-1)
        improved = False
        for _ in range(6):
            try:
                step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), g)
            except np.linalg.LinAlgError:
                break
            R1 = _rodrigues(step[:3]) @ R
            t1 = t + np.array([step[3] * t[2] / K[0, 0], step[4] * t[2] / K[1, 1], 0.0])
            if depth:
                t1 = t1 + step[5] * t
            c1, p1 = evaluate(R1, t1)
            if c1 < cost:
                R, t, cost, parts, lam = R1, t1, c1, p1, max(lam / 10, 1e-6)
                improved = True
                break
            lam *= 10
        if not improved or np.abs(step).max() < 1e-5:
            break
    return R, t, first, cost
