"""Crop geometry: template intrinsics, virtual box crops and bounding-box crops."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from posekit.geometry.crops import bbox_crop, template_K, virtual_box_crop, warp_points
from posekit.geometry.poses import (
    apply_inplane,
    look_at,
    project,
    random_rotations,
    rot_z,
    transform,
)
from posekit.geometry.sphere import get_preset, icosphere, select_views

K_LM = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
seeds = st.integers(0, 2**32 - 1)
sizes = st.sampled_from([64, 224, 97])


def _random_pose(rng: np.random.Generator):
    R = random_rotations(1, rng)[0]
    t = np.array([rng.uniform(-250, 250), rng.uniform(-200, 200), rng.uniform(300, 1500)])
    return R, t


def _template_dirs() -> np.ndarray:
    ids = select_views(4, "full")
    return icosphere(4)[np.concatenate([[0, 11], ids[::37]])]  # both poles + a sample


def test_template_K_values():
    np.testing.assert_array_equal(template_K(224), [[448, 0, 111.5], [0, 448, 111.5], [0, 0, 1]])
    np.testing.assert_array_equal(template_K(64), [[128, 0, 31.5], [0, 128, 31.5], [0, 0, 1]])
    assert template_K(100, 1000.0, 250.0)[0, 0] == 400.0
    with pytest.raises(ValueError):
        template_K(0)
    with pytest.raises(ValueError):
        template_K(64, box_side_mm=0.0)


def test_template_K_box_spans_image():
    K = template_K(224)
    corners = np.array([[-100.0, -100.0, 400.0], [100.0, 100.0, 400.0]])
    np.testing.assert_allclose(project(K, corners), [[-0.5, -0.5], [223.5, 223.5]])


@pytest.mark.parametrize("size", [64, 224])
def test_template_pose_crops_onto_itself(size):
    K = template_K(size)
    R, t = look_at(_template_dirs())
    for Ri, ti in zip(R, t, strict=True):
        crop = virtual_box_crop(K, Ri, ti, size)
        np.testing.assert_allclose(crop.R_c2v, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(crop.H, np.eye(3), atol=1e-9)
        np.testing.assert_allclose(crop.K_crop, K, atol=1e-12)
        np.testing.assert_allclose(crop.R_m2c, Ri, atol=1e-12)
        np.testing.assert_allclose(crop.t_m2c, ti, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2561), st.floats(-360.0, 360.0))
def test_align_up_removes_inplane(view_id, theta_deg):
    R0, t0 = look_at(icosphere(4)[view_id])
    R, t = apply_inplane(R0, t0, theta_deg)
    crop = virtual_box_crop(template_K(64), R, t, 64)
    np.testing.assert_allclose(crop.R_c2v, rot_z(theta_deg), atol=1e-9)
    np.testing.assert_allclose(crop.R_m2c, R0, atol=1e-9)


@pytest.mark.parametrize("view_id", [0, 11])  # poles: the fallback axis rule
@pytest.mark.parametrize("theta_deg", [0.0, 30.0, -135.0])
def test_align_up_removes_inplane_at_poles(view_id, theta_deg):
    R0, t0 = look_at(icosphere(4)[view_id])
    crop = virtual_box_crop(template_K(64), *apply_inplane(R0, t0, theta_deg), 64)
    np.testing.assert_allclose(crop.R_c2v, rot_z(theta_deg), atol=1e-12)
    np.testing.assert_allclose(crop.R_m2c, R0, atol=1e-12)


def test_tless_templates_crop_to_their_base_view():
    views = get_preset("tless").views()
    for i in range(0, len(views), 997):
        crop = virtual_box_crop(template_K(64), views.R_m2c[i], views.t_m2c[i], 64)
        np.testing.assert_allclose(crop.R_m2c, views.R_m2c[i - i % 36], atol=1e-9)


def _box_corners_in_camera(crop, box_side_mm: float) -> np.ndarray:
    half = box_side_mm / 2.0
    corners_v = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
    corners_v = corners_v + crop.t_m2c
    return corners_v @ crop.R_c2v  # virtual camera -> original camera frame (R_c2v.T @ x)


@settings(max_examples=100, deadline=None)
@given(seeds, sizes, st.sampled_from([200.0, 150.0]), st.booleans())
def test_crop_centre_and_box_corners(seed, size, side_mm, align_up):
    R, t = _random_pose(np.random.default_rng(seed))
    crop = virtual_box_crop(K_LM, R, t, size, box_side_mm=side_mm, align_up=align_up)
    c = (size - 1) / 2.0
    origin_px = project(K_LM, t[None])
    np.testing.assert_allclose(warp_points(crop.H, origin_px), [[c, c]], atol=1e-8)
    corners_px = project(K_LM, _box_corners_in_camera(crop, side_mm))
    expected = [[-0.5, -0.5], [size - 0.5, -0.5], [size - 0.5, size - 0.5], [-0.5, size - 0.5]]
    np.testing.assert_allclose(warp_points(crop.H, corners_px), expected, atol=1e-7)
    np.testing.assert_allclose(crop.t_m2c, [0, 0, np.linalg.norm(t)], atol=1e-12)
    np.testing.assert_allclose(crop.R_m2c, crop.R_c2v @ R, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(seeds, sizes, st.booleans())
def test_crop_homography_consistency(seed, size, align_up):
    rng = np.random.default_rng(seed)
    R, t = _random_pose(rng)
    crop = virtual_box_crop(K_LM, R, t, size, align_up=align_up)
    X = rng.uniform(-100, 100, (12, 3))
    uv = project(K_LM, transform(R, t, X))
    uv_crop = project(crop.K_crop, transform(crop.R_m2c, crop.t_m2c, X))
    np.testing.assert_allclose(warp_points(crop.H, uv), uv_crop, atol=1e-7)


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_align_up_puts_object_z_up(seed):
    R, t = _random_pose(np.random.default_rng(seed))
    z_in_crop = virtual_box_crop(K_LM, R, t, 64).R_m2c[:, 2]
    assert abs(z_in_crop[0]) < 1e-12 and z_in_crop[1] <= 0


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_keep_camera_up(seed):
    R, t = _random_pose(np.random.default_rng(seed))
    crop = virtual_box_crop(K_LM, R, t, 64, align_up=False)
    assert abs(crop.R_c2v[0, 1]) < 1e-12  # virtual x stays perpendicular to the camera's y
    assert crop.R_c2v[1, 1] > 0
    centred = virtual_box_crop(K_LM, R, np.array([0, 0, 700.0]), 64, align_up=False)
    np.testing.assert_allclose(centred.R_c2v, np.eye(3), atol=1e-15)


def test_bbox_crop_hand_computed():
    # pixels 10..39 x 20..69: centre (24.5, 44.5); the square of side 50 spans
    # [-0.5, 49.5] x [19.5, 69.5]
    crop = bbox_crop(K_LM, (10, 20, 30, 50), 100)
    np.testing.assert_allclose(crop.square_xywh, [0.0, 20.0, 50.0, 50.0])
    np.testing.assert_allclose(crop.H, [[2, 0, 0.5], [0, 2, -39.5], [0, 0, 1]])
    np.testing.assert_allclose(warp_points(crop.H, np.array([24.5, 44.5])), [49.5, 49.5])


def test_bbox_crop_of_whole_square_image_is_identity():
    crop = bbox_crop(K_LM, (0, 0, 64, 64), 64)
    np.testing.assert_allclose(crop.H, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(crop.K_crop, K_LM)


@settings(max_examples=100, deadline=None)
@given(st.floats(-50, 600), st.floats(-50, 400), st.floats(1, 300), st.floats(1, 300),
       sizes, st.floats(0.5, 2.0))
def test_bbox_crop_corners_and_K(x, y, w, h, size, scale):
    crop = bbox_crop(K_LM, (x, y, w, h), size, scale=scale)
    x0, y0, s, s2 = crop.square_xywh
    assert s == s2 == pytest.approx(max(w, h) * scale)
    assert x0 + (s - 1) / 2 == pytest.approx(x + (w - 1) / 2)  # same centre
    corners = np.array([[x0 - 0.5, y0 - 0.5], [x0 + s - 0.5, y0 + s - 0.5]])
    np.testing.assert_allclose(warp_points(crop.H, corners),
                               [[-0.5, -0.5], [size - 0.5, size - 0.5]], atol=1e-9)
    np.testing.assert_allclose(crop.K_crop, crop.H @ K_LM)
    X = np.array([[10.0, -20.0, 500.0], [-40.0, 30.0, 900.0]])
    np.testing.assert_allclose(project(crop.K_crop, X), warp_points(crop.H, project(K_LM, X)),
                               atol=1e-9)


def test_bbox_crop_errors():
    with pytest.raises(ValueError):
        bbox_crop(K_LM, (0, 0, 0, 0), 64)
    with pytest.raises(ValueError):
        bbox_crop(K_LM, (0, 0, 5, 5), 0)


def test_warp_points_shapes():
    H = np.diag([2.0, 3.0, 1.0])
    assert warp_points(H, np.ones((5, 2))).shape == (5, 2)
    np.testing.assert_allclose(warp_points(H, np.array([1.0, 1.0])), [2.0, 3.0])


def test_mask_box_is_the_bop_box_and_the_pose_box_its_pixel_edges():
    from matcher.engine.pose import bbox_of_mask
    from posekit.geometry.crops import mask_box

    m = np.zeros((6, 10), np.uint8)
    m[1:4, 2:8] = 1  # pixels x 2..7, y 1..3
    np.testing.assert_array_equal(mask_box(m), [2, 1, 6, 3])  # top-left pixel, pixel counts
    np.testing.assert_array_equal(bbox_of_mask(m), [1.5, 0.5, 6, 3])  # the same box's edges
    with pytest.raises(ValueError, match="empty mask"):
        mask_box(np.zeros((3, 3)))
