"""Robust PnP from a guess (``matcher.robust_pnp``): known answers on synthetic points (exact
matches, noise, bounded outliers as guided matching leaves them), determinism, the analytic
Jacobian against finite differences, and points behind the camera."""

from __future__ import annotations

import numpy as np
import pytest

from matcher.robust_pnp import _jacobian, project, robust_pnp
from posekit.geometry.pose_error import geodesic_deg, rotation_vector_matrix

K = np.array([[600.0, 0, 112], [0, 600.0, 112], [0, 0, 1]])


def _scene(seed: int, outliers: float = 0.0, noise_px: float = 0.0, n: int = 400):
    """Object points (mm, a 40 mm blob at 600 mm), their true pixels with noise, and a
    fraction of outliers displaced up to 16 px (the first matching round's radius)."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 3)) * 40
    R = rotation_vector_matrix(np.deg2rad([20.0, 30.0, 10.0]))
    t = np.array([5.0, -3.0, 600.0])
    uv = project(X, K, R, t)[2] + rng.normal(size=(n, 2)) * noise_px
    bad = rng.random(n) < outliers
    uv[bad] += rng.uniform(-16, 16, (int(bad.sum()), 2))
    return X, uv, R, t, rng


def _start(R, t, rot_deg=(8.0, -6.0, 5.0), shift_mm=(10.0, 5.0, 30.0)):
    return rotation_vector_matrix(np.deg2rad(rot_deg)) @ R, t + np.asarray(shift_mm)


def test_exact_matches_give_the_pose():
    X, uv, R, t, _ = _scene(0)
    R1, t1 = robust_pnp(X, uv, K, *_start(R, t), iterations=20)
    assert float(geodesic_deg(R1, R)) < 1e-3
    np.testing.assert_allclose(t1, t, atol=1e-2)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_bounded_outliers_and_noise_are_rejected(seed):
    """30 % of the matches up to 16 px off and 0.5 px noise on the rest: within 0.3 deg and
    2 mm of depth (a plain least-squares fit from the same start is pulled further)."""
    X, uv, R, t, _ = _scene(seed, outliers=0.3, noise_px=0.5)
    R0, t0 = _start(R, t)
    R1, t1 = robust_pnp(X, uv, K, R0, t0)
    assert float(geodesic_deg(R1, R)) < 0.3
    assert abs(t1[2] - t[2]) < 2.0 and np.linalg.norm(t1[:2] - t[:2]) < 0.5
    R2, t2 = robust_pnp(X, uv, K, R0, t0, scales_px=(1e6,), iterations=30)  # ~ plain LSQ
    assert float(geodesic_deg(R2, R)) > float(geodesic_deg(R1, R))


def test_deterministic_and_the_start_is_kept_without_a_better_pose():
    X, uv, R, t, _ = _scene(4, outliers=0.3, noise_px=0.5)
    R0, t0 = _start(R, t)
    a, b = robust_pnp(X, uv, K, R0, t0), robust_pnp(X, uv, K, R0, t0)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    R1, t1 = robust_pnp(X, uv, K, R0, t0, iterations=0)
    np.testing.assert_array_equal(R1, R0)
    np.testing.assert_array_equal(t1, t0)


def test_jacobian_matches_finite_differences():
    X, _, R, t, _ = _scene(5, n=20)
    Xc, z, uv = project(X, K, R, t)
    A = _jacobian(Xc - t, Xc, z, K[0, 0], K[1, 1])  # (2, M, 6)
    h = 1e-6
    for k in range(6):
        step = np.zeros(6)
        step[k] = h
        uv1 = project(X, K, rotation_vector_matrix(step[:3]) @ R, t + step[3:])[2]
        num = (uv1 - uv) / h
        np.testing.assert_allclose(A[0, :, k], num[:, 0], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(A[1, :, k], num[:, 1], rtol=1e-4, atol=1e-4)


def test_points_behind_the_camera_do_not_break_it():
    """A fifth of the points lie behind the camera at the start (their matches wrong): they
    weigh nothing there, and the rest still give the pose."""
    X, uv, R, t, rng = _scene(6)
    R0, t0 = _start(R, t)
    X = X.copy()
    behind = np.array([0.0, 0.0, -100.0]) + rng.normal(size=(80, 3)) * 20  # camera frame
    X[:80] = (behind - t0) @ R0  # object frame under the start pose
    assert np.all(project(X[:80], K, R0, t0)[0][:, 2] < 0)
    R1, t1 = robust_pnp(X, uv, K, R0, t0)
    assert np.all(np.isfinite(R1)) and np.all(np.isfinite(t1))
    assert float(geodesic_deg(R1, R)) < 0.5 and abs(t1[2] - t[2]) < 3.0
