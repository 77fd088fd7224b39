"""Robust PnP from a guess: iteratively re-weighted Gauss-Newton on the reprojection error, a
deterministic stand-in for RANSAC when the guess is near (the search's template pose).

    from matcher.robust_pnp import robust_pnp
    R, t = robust_pnp(X_m, uv, K, R0, t0, scales_px=(16.0, 8.0, 4.0))

``X_m`` (M, 3) mm object points, ``uv`` (M, 2) px their matches in the image, ``K`` (3, 3) px,
``R0`` (3, 3), ``t0`` (3,) mm the start pose (object to camera, OpenCV). Each scale of
``scales_px`` (px, coarse to fine: graduated non-convexity) runs Gauss-Newton steps on the
Cauchy loss ``log(1 + |e|^2 / s^2)`` of the reprojection errors ``e``, with Marquardt damping and
a step kept only when the cost falls. Points behind the camera weigh nothing.

Why: guided matching already keeps each match within its search radius of the guess's
projection, so the outliers are bounded and a graduated robust loss from the guess finds the
inlier pose without random minimal samples. RANSAC's 200 draws cost about 16 ms per hypothesis
on 2 cores, and its random draw flips queries across Acc15's threshold from run to run.
"""

from __future__ import annotations

import numpy as np

from posekit.geometry.pose_error import rotation_vector_matrix


def project(X: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
    """Camera points (M, 3) mm, their depths (M,) (clamped to 1e-6) and pixels (M, 2)."""
    Xc = X @ R.T + t
    z = np.maximum(Xc[:, 2], 1e-6)
    uv = np.stack([K[0, 0] * Xc[:, 0] / z + K[0, 2], K[1, 1] * Xc[:, 1] / z + K[1, 2]], 1)
    return Xc, z, uv


def _cost(e2: np.ndarray, front: np.ndarray, s2: float) -> float:
    return float(np.where(front, np.log1p(e2 / s2), np.log1p(1e6)).mean())


def _jacobian(Y, Xc, z, fx: float, fy: float) -> np.ndarray:
    """(2, M, 6) derivatives of (u, v) by a rotation about the camera axes (rad, applied to
    ``Y = R X``; columns e_k x Y) and by t (mm)."""
    au, bu = fx / z, -fx * Xc[:, 0] / z ** 2  # du = au dX + bu dZ
    av, bv = fy / z, -fy * Xc[:, 1] / z ** 2  # dv = av dY + bv dZ
    Yx, Yy, Yz = Y[:, 0], Y[:, 1], Y[:, 2]
    zero = np.zeros_like(z)
    Ju = np.stack([bu * Yy, au * Yz - bu * Yx, -au * Yy, au, zero, bu], 1)
    Jv = np.stack([-av * Yz + bv * Yy, -bv * Yx, av * Yx, zero, av, bv], 1)
    return np.stack([Ju, Jv])


def robust_pnp(X_m: np.ndarray, uv: np.ndarray, K: np.ndarray, R0: np.ndarray,
               t0: np.ndarray, scales_px=(16.0, 8.0, 4.0), iterations: int = 8
               ) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), t (3,) mm): see the module's docstring. ``iterations``: steps per scale."""
    X = np.asarray(X_m, np.float64)
    obs = np.asarray(uv, np.float64)
    K = np.asarray(K, np.float64)
    R, t = np.asarray(R0, np.float64), np.asarray(t0, np.float64).reshape(3)
    fx, fy = K[0, 0], K[1, 1]
    for s in scales_px:
        s2 = float(s) ** 2
        lam = 1e-3
        Xc, z, p = project(X, K, R, t)
        front = Xc[:, 2] > 1e-6
        e = p - obs
        cost = _cost((e * e).sum(1), front, s2)
        for _ in range(int(iterations)):
            w = np.where(front, 1.0 / (1.0 + (e * e).sum(1) / s2), 0.0)
            A = _jacobian(Xc - t, Xc, z, fx, fy)  # (2, M, 6)
            Aw = A * w[None, :, None]
            H = Aw[0].T @ A[0] + Aw[1].T @ A[1]
            g = Aw[0].T @ e[:, 0] + Aw[1].T @ e[:, 1]
            improved, step = False, np.zeros(6)
            for _ in range(6):
                try:
                    step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), g)
                except np.linalg.LinAlgError:
                    break
                R1, t1 = rotation_vector_matrix(step[:3]) @ R, t + step[3:]
                Xc1, z1, p1 = project(X, K, R1, t1)
                front1 = Xc1[:, 2] > 1e-6
                e1 = p1 - obs
                c1 = _cost((e1 * e1).sum(1), front1, s2)
                if c1 < cost:
                    R, t, cost, lam = R1, t1, c1, max(lam / 10, 1e-7)
                    Xc, z, front, e = Xc1, z1, front1, e1
                    improved = True
                    break
                lam *= 10
            if not improved or (np.abs(step[:3]).max() < 1e-5 and
                                np.abs(step[3:]).max() < 1e-3 * max(abs(t[2]), 1.0)):
                break
    return R, t
