"""matcher.evaluation.vsd: the numpy depth rasteriser and the Visible Surface Discrepancy
(BOP "step" VSD).

Layers: shapes and dtypes; numerics against hand-computed cases (pixel counts from K, analytic
ray-plane depths, VSD from pixel counts of synthetic depth images); exceptions for bad input.
"""

from __future__ import annotations

import numpy as np
import pytest

from matcher.data.raster import render_silhouette
from matcher.evaluation.vsd import pose_vsd, render_depth_mm, vsd_error, vsd_recall
from posekit.geometry.poses import look_at

HW = (48, 64)  # H != W so that a transposed image fails
K = np.array([[100.0, 0.0, 32.0], [0.0, 120.0, 23.5], [0.0, 0.0, 1.0]])
I3 = np.eye(3)


def _rect(half_x: float, half_y: float, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    V = np.array([[-half_x, -half_y, z], [half_x, -half_y, z], [half_x, half_y, z],
                  [-half_x, half_y, z]])
    return V, np.array([[0, 1, 2], [0, 2, 3]])


def _sphere(n_lat: int, n_lon: int, r: float) -> tuple[np.ndarray, np.ndarray]:
    th = np.linspace(0, np.pi, n_lat + 1)[:, None]
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)[None]
    V = r * np.stack(np.broadcast_arrays(np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph),
                                         np.cos(th)), -1).reshape(-1, 3)
    i, j = np.mgrid[0:n_lat, 0:n_lon]
    a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
    F = np.concatenate([np.stack([a, a + n_lon, b], -1), np.stack([b, a + n_lon, b + n_lon], -1)])
    return V, F.reshape(-1, 3)


# ---------------------------------------------------------------- render_depth_mm

def test_fronto_parallel_rectangle_depth_and_pixel_count():
    # 40 x 20 mm at z = 500: u in 32 +- 100 * 20 / 500 = [28, 36] (edges included: 9 columns),
    # v in 23.5 +- 120 * 10 / 500 = [21.1, 25.9] (rows 22..25: 4 rows) -> 36 pixels
    V, F = _rect(20.0, 10.0)
    d = render_depth_mm(V, F, K, I3, [0.0, 0.0, 500.0], HW)
    assert d.shape == HW and d.dtype == np.float64
    expected = np.zeros(HW, bool)
    expected[22:26, 28:37] = True
    np.testing.assert_array_equal(d > 0, expected)
    np.testing.assert_array_equal(d[expected], 500.0)  # exactly
    np.testing.assert_array_equal(d > 0, render_silhouette(V, F, K, I3, [0, 0, 500.0], HW) > 0)


def test_tilted_plane_matches_ray_plane_intersection():
    V, F = _rect(30.0, 25.0)
    R, _ = look_at(np.array([0.5, -0.3, 1.0]))
    t = np.array([4.0, -3.0, 400.0])
    d = render_depth_mm(V, F, K, R, t, HW)
    covered = d > 0
    assert covered.sum() > 100
    np.testing.assert_array_equal(covered, render_silhouette(V, F, K, R, t, HW) > 0)
    v, u = np.nonzero(covered)
    rays = np.linalg.solve(K, np.stack([u, v, np.ones_like(u)]).astype(float))  # z = 1
    n = R[:, 2]  # plane normal in the camera frame, through t
    z = (n @ t) / (n @ rays)
    np.testing.assert_allclose(d[covered], z, rtol=1e-6)
    assert np.ptp(z) > 10.0  # really tilted


@pytest.mark.parametrize("order", [[0, 1], [1, 0]])
def test_nearer_triangle_wins(order):
    V = np.array([[-40, -40, 400], [40, -40, 400], [0, 40, 400],  # near, pointing down
                  [-40, 40, 600], [40, 40, 600], [0, -40, 600.0]])  # far, pointing up
    F = np.array([[0, 1, 2], [3, 4, 5]])[order]
    d = render_depth_mm(V, F, K, I3, np.zeros(3), HW)
    near = render_silhouette(V, F[F[:, 0] == 0], K, I3, np.zeros(3), HW) > 0
    far = render_silhouette(V, F[F[:, 0] == 3], K, I3, np.zeros(3), HW) > 0
    assert (near & far).sum() > 20 and (far & ~near).sum() > 20
    np.testing.assert_allclose(d[near], 400.0, rtol=1e-12)
    np.testing.assert_allclose(d[far & ~near], 600.0, rtol=1e-12)
    np.testing.assert_array_equal(d[~near & ~far], 0.0)


def test_sphere_mask_and_depth():
    V, F = _sphere(30, 40, 50.0)
    t = np.array([3.0, -2.0, 300.0])
    d = render_depth_mm(V, F, K, I3, t, HW)
    np.testing.assert_array_equal(d > 0, render_silhouette(V, F, K, I3, t, HW) > 0)
    v, u = np.nonzero(d > 0)
    rays = np.linalg.solve(K, np.stack([u, v, np.ones_like(u)]).astype(float)).T
    a, b = (rays**2).sum(1), -2 * rays @ t
    disc = b * b - 4 * a * (t @ t - 50.0**2)
    inner = disc > 0.5 * disc.max()  # away from the grazing rim: facets within 1 mm
    z = (-b - np.sqrt(disc)) / (2 * a)  # near side: the back of the sphere is hidden
    assert inner.sum() > 50
    np.testing.assert_allclose(d[v, u][inner], z[inner], atol=1.0)


def test_behind_camera_and_outside_and_empty():
    V, F = _rect(20.0, 10.0)
    assert not render_depth_mm(V + [0, 0, 1], F, K, I3, [0, 0, -1.0], HW).any()  # z = 0
    assert not render_depth_mm(V, F, K, I3, [5000.0, 0, 500.0], HW).any()  # off-image
    assert not render_depth_mm(V, F[:0], K, I3, [0, 0, 500.0], HW).any()


def test_render_in_small_chunks_is_the_same(monkeypatch):
    import matcher.data.raster

    V, F = _sphere(12, 16, 50.0)
    t = np.array([3.0, -2.0, 250.0])
    whole = render_depth_mm(V, F, K, I3, t, HW)
    monkeypatch.setattr(matcher.data.raster, "_CHUNK", 40)
    np.testing.assert_array_equal(render_depth_mm(V, F, K, I3, t, HW), whole)


@pytest.mark.parametrize("kwargs, match", [
    ({"vertices_mm": np.zeros((4, 2))}, "vertices_mm"),
    ({"faces": np.array([[0, 1, 2, 3]])}, "faces"),
    ({"faces": np.array([[0, 1, 4]])}, "faces"),
    ({"faces": np.array([[0.0, 1.0, 2.0]])}, "faces"),
    ({"K": np.eye(3)[:2]}, "K"),
    ({"R_m2c": np.eye(4)}, "R_m2c"),
    ({"t_m2c": np.zeros(2)}, "t_m2c"),
    ({"image_hw": (0, 5)}, "image_hw"),
])
def test_render_bad_input(kwargs, match):
    V, F = _rect(20.0, 10.0)
    args = {"vertices_mm": V, "faces": F, "K": K, "R_m2c": I3, "t_m2c": [0, 0, 500.0],
            "image_hw": HW, **kwargs}
    with pytest.raises(ValueError, match=match):
        render_depth_mm(**args)


# ---------------------------------------------------------------- vsd_error

def _block(cols: slice, z: float, rows: slice = slice(10, 20)) -> np.ndarray:
    d = np.zeros((30, 40))
    d[rows, cols] = z
    return d


GT = _block(slice(10, 20), 500.0)  # 10 x 10 = 100 pixels at 500 mm
WALL = np.where(GT > 0, GT, 1000.0)  # test scene: the object in front of a wall


@pytest.mark.parametrize("test", [np.zeros_like(GT), WALL])
def test_vsd_identical_disjoint_shifted(test):
    assert vsd_error(GT, GT, test) == 0.0
    assert vsd_error(_block(slice(25, 35), 500.0), GT, test) == 1.0
    # shifted by 5 columns: intersection 50, union 150
    assert vsd_error(_block(slice(15, 25), 500.0), GT, test) == pytest.approx(1 - 50 / 150)


@pytest.mark.parametrize("dz, expected", [(10.0, 0.0), (18.0, 0.0), (19.9, 0.0), (20.0, 1.0),
                                          (30.0, 1.0), (-30.0, 1.0), (-10.0, 0.0)])
def test_vsd_depth_offset_against_tau(dz, expected):
    # est behind the test surface by more than delta (18, 19.9, 20, 30) is still visible where
    # the GT is (bop_toolkit's estimate_visib_mask_est), so only tau decides
    assert vsd_error(GT + dz * (GT > 0), GT, WALL) == expected


def test_vsd_half_occluded():
    test = WALL.copy()
    test[10:20, 10:15] = 300.0  # occluder over the left half of the GT: GT visible 15..19
    # est shifted right: visible 15..24 (wall behind 20..24), union 100, match 50
    assert vsd_error(_block(slice(15, 25), 500.0), GT, test) == pytest.approx(0.5)
    # est shifted left: visible 5..9 only (10..14 hidden, not GT-visible) -> no intersection
    assert vsd_error(_block(slice(5, 15), 500.0), GT, test) == 1.0
    assert vsd_error(GT, GT, test) == 0.0
    # missing depth (0) counts as visible: the hidden half comes back, as without the occluder
    test[10:20, 10:15] = 0.0
    assert vsd_error(_block(slice(15, 25), 500.0), GT, test) == pytest.approx(1 - 50 / 150)


def test_vsd_delta_boundary_and_empty_union():
    est = _block(slice(15, 25), 515.0)  # shifted by 5 columns, 15 mm behind a surface at 500
    test = np.full_like(GT, 500.0)
    # 515 <= 500 + delta: est visible (100 px), union 150, the 50 shared pixels match (15 < tau)
    assert vsd_error(est, GT, test) == pytest.approx(1 - 50 / 150)
    # delta 14: est visible only where the GT is (50 px): union 100, match 50
    assert vsd_error(est, GT, test, delta_mm=14.0) == pytest.approx(0.5)
    # roles swapped: the GT 15 mm behind the test surface is visible (<= delta) too
    assert vsd_error(GT, est, test) == pytest.approx(1 - 50 / 150)
    assert vsd_error(GT, est, test, delta_mm=14.0) == 1.0
    zero = np.zeros_like(GT)
    assert vsd_error(zero, zero, zero) == 1.0  # empty union: 1, as bop_toolkit
    assert vsd_error(zero, GT, GT) == 1.0


def test_vsd_with_K_compares_ray_distances():
    # pixel (10, 0) with fx = 10, cx = 0 lies on a ray at 45 deg: distance = sqrt(2) * depth
    Kd = np.array([[10.0, 0, 0], [0, 10.0, 0], [0, 0, 1]])
    gt, est = np.zeros((1, 11)), np.zeros((1, 11))
    gt[0, 10], est[0, 10] = 500.0, 515.0
    test = np.zeros_like(gt)
    assert vsd_error(est, gt, test) == 0.0  # 15 mm < tau in z
    assert vsd_error(est, gt, test, K=Kd) == 1.0  # 21.2 mm >= tau along the ray
    gt[0, 0], est[0, 0] = 500.0, 515.0  # on the axis: 15 mm either way
    assert vsd_error(est, gt, test, K=Kd) == pytest.approx(0.5)


@pytest.mark.parametrize("shapes", [((30, 40), (30, 41), (30, 40)), ((30, 40), (30, 40), (40, 30)),
                                    ((30, 40, 1), (30, 40, 1), (30, 40, 1)), ((5,), (5,), (5,))])
def test_vsd_bad_shapes(shapes):
    with pytest.raises(ValueError):
        vsd_error(*(np.zeros(s) for s in shapes))


def test_vsd_bad_parameters():
    with pytest.raises(ValueError):
        vsd_error(GT, GT, GT, tau_mm=0.0)
    with pytest.raises(ValueError):
        vsd_error(GT, GT, GT, delta_mm=-1.0)
    with pytest.raises(ValueError, match="K"):
        vsd_error(GT, GT, GT, K=np.eye(2))


# ---------------------------------------------------------------- vsd_recall and pose_vsd

def test_vsd_recall():
    assert vsd_recall([0.1, 0.29, 0.3, 0.5]) == 0.5  # strictly below 0.3
    assert vsd_recall(np.array([[0.0, 1.0], [0.2, 0.4]]), threshold=0.45) == 0.75
    assert vsd_recall(e for e in (0.0, 0.9)) == 0.5
    assert vsd_recall([np.nan, 0.0]) == 0.5  # NaN is a failure
    assert vsd_recall([]) == 0.0
    assert vsd_recall(np.zeros(0)) == 0.0


def test_pose_vsd_plane():
    V, F = _rect(20.0, 15.0)
    t = np.array([2.0, -1.0, 500.0])
    test = render_depth_mm(V, F, K, I3, t, HW)
    assert pose_vsd(V, F, K, I3, t, I3, t, test, HW) == 0.0
    assert pose_vsd(V, F, K, I3, t + [0, 0, 100.0], I3, t, test, HW) == 1.0
    assert pose_vsd(V, F, K, I3, t + [0, 0, 10.0], I3, t, test, HW) < 0.3  # footprint shrinks
    with pytest.raises(ValueError, match="depth_test"):
        pose_vsd(V, F, K, I3, t, I3, t, test[:-1], HW)

