"""The featuremetric stage (``matcher.featuremetric.align``): known answers on a smooth random
feature field (a perturbed pose returns to the one that made the template's features), its
tolerance of outlier points, the depth option, the bilinear sampler's derivatives against
finite differences, and the refiner's use of it on a real Cycles bank."""

from __future__ import annotations

import numpy as np

from matcher.featuremetric import _sample, align
from posekit.geometry.pose_error import geodesic_deg, rotation_vector_matrix

STRIDE = 4
K = np.array([[500.0, 0, 111.5], [0, 500.0, 111.5], [0, 0, 1]])


def _field(seed: int = 0, C: int = 24, size: int = 56) -> np.ndarray:
    """(C, size, size) unit-norm features, smooth over about 2 cells."""
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(C, size + 8, size + 8))
    kernel = np.exp(-0.5 * (np.arange(-4, 5) / 1.5) ** 2)
    for axis in (1, 2):
        f = np.apply_along_axis(lambda v: np.convolve(v, kernel, "same"), axis, f)
    f = f[:, 4:-4, 4:-4]
    return (f / np.linalg.norm(f, axis=0)).astype(np.float32)


def _hwc(q: np.ndarray) -> np.ndarray:
    """The (h, w, C) layout ``_sample`` reads, from a (C, h, w) map."""
    return np.ascontiguousarray(np.moveaxis(q.astype(np.float64), 0, -1))


def _scene(seed: int = 0):
    """A field, 3D points (mm) and the features they see under the true pose (R, t)."""
    rng = np.random.default_rng(seed)
    q = _field(seed)
    X = rng.uniform(-40, 40, size=(800, 3))
    R = rotation_vector_matrix(np.deg2rad([20.0, 30.0, 10.0]))
    t = np.array([3.0, -2.0, 600.0])
    Xc = X @ R.T + t
    uv = (Xc @ K.T)[:, :2] / Xc[:, 2:]
    f, _, inside = _sample(_hwc(q), uv, STRIDE)
    assert inside.all()
    return q, X, f / np.linalg.norm(f, axis=1, keepdims=True), R, t


def _perturbed(R, t, rot_deg=(2.0, -1.5, 3.0), shift_mm=(2.0, 1.5, 0.0)):
    return rotation_vector_matrix(np.deg2rad(rot_deg)) @ R, t + np.asarray(shift_mm)


def test_a_perturbed_pose_returns_to_the_true_one():
    q, X, F, R, t = _scene()
    R0, t0 = _perturbed(R, t)
    assert float(geodesic_deg(R0, R)) > 3.5
    R1, t1, before, after = align(q, K, R0, t0, F, X, STRIDE)
    assert after < 1e-6 < before
    assert float(geodesic_deg(R1, R)) < 0.01
    assert np.abs(t1 - t).max() < 0.01
    assert t1[2] == t0[2]  # the depth stays unless asked


def test_outlier_points_barely_move_the_answer():
    """A quarter of the points carry random features (occluders): the Cauchy cost keeps the
    pose within 0.3 deg."""
    q, X, F, R, t = _scene(1)
    rng = np.random.default_rng(5)
    bad = rng.random(len(F)) < 0.25
    F = F.copy()
    F[bad] = rng.normal(size=(bad.sum(), F.shape[1]))
    F /= np.linalg.norm(F, axis=1, keepdims=True)
    R1, t1, _, _ = align(q, K, *_perturbed(R, t), F, X, STRIDE)
    assert float(geodesic_deg(R1, R)) < 0.3
    assert np.abs(t1[:2] - t[:2]).max() < 0.5


def test_depth_moves_only_when_asked():
    q, X, F, R, t = _scene(2)
    R0, t0 = _perturbed(R, t, shift_mm=(1.0, 0.0, 0.0))
    t0 = t0 * 1.03  # 18 mm too far along the ray
    R1, t1, _, after = align(q, K, R0, t0, F, X, STRIDE, {"depth": True})
    assert abs(t1[2] - t[2]) < 1.0 and after < 1e-4
    _, t2, _, _ = align(q, K, R0, t0, F, X, STRIDE)
    assert t2[2] == t0[2]


def test_no_step_is_taken_at_the_optimum_and_costs_never_rise():
    q, X, F, R, t = _scene(3)
    R1, t1, before, after = align(q, K, R, t, F, X, STRIDE)
    assert after <= before < 1e-12
    assert float(geodesic_deg(R1, R)) < 1e-6
    R0, t0 = _perturbed(R, t, rot_deg=(10.0, 0, 0))
    _, _, before, after = align(q, K, R0, t0, F, X, STRIDE, {"iterations": 2})
    assert after <= before


def test_sampler_derivatives_match_finite_differences():
    q = _hwc(_field(4))
    rng = np.random.default_rng(0)
    uv = rng.uniform(20, 200, size=(50, 2))
    f, d, inside = _sample(q, uv, STRIDE)
    eps = 1e-4
    for k in range(2):
        e = np.zeros(2)
        e[k] = eps
        num = (_sample(q, uv + e, STRIDE)[0] - _sample(q, uv - e, STRIDE)[0]) / (2 * eps)
        np.testing.assert_allclose(d[:, :, k], num, atol=1e-6)
    _, _, out = _sample(q, np.array([[-10.0, 50.0], [50.0, 400.0]]), STRIDE)
    assert not out.any()
