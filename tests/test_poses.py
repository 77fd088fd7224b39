"""Look-at templates, in-plane rotations, projection and OpenCV <-> Blender camera conversions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from posekit.geometry.poses import (
    apply_inplane,
    blender_camera_matrix_world,
    inplane_image_rotation_2x3,
    is_rotation,
    look_at,
    opencv_to_blender_pose,
    pose_from_blender_matrix_world,
    project,
    quaternion_to_matrix,
    random_rotations,
    rot_z,
    transform,
    unproject,
)

direction = arrays(np.float64, (3,), elements=st.floats(-1, 1)).filter(
    lambda v: np.linalg.norm(v) > 1e-2)
angle_deg = st.floats(-720.0, 720.0)
seeds = st.integers(0, 2**32 - 1)


def _random_pose(rng: np.random.Generator, n: int = 1):
    R = random_rotations(n, rng)
    t = np.column_stack([rng.uniform(-200, 200, (n, 2)), rng.uniform(300, 1500, n)])
    return R, t


def test_look_at_north_pole_matches_reference():
    R, t = look_at(np.array([0.0, 0.0, 1.0]))
    np.testing.assert_array_equal(R, [[-1, 0, 0], [0, 1, 0], [0, 0, -1]])
    np.testing.assert_array_equal(t, [0, 0, 400])


def test_look_at_south_pole():
    R, _ = look_at(np.array([0.0, 0.0, -1.0]))
    np.testing.assert_array_equal(R, [[-1, 0, 0], [0, -1, 0], [0, 0, 1]])


def test_look_at_reference_view():
    # First pose of the reference's half_sphere_level2.npy (rounded to 6 decimals there).
    R_ref = np.array([[-0.238732, -0.971085, 0.0],
                      [-0.113957, 0.028015, -0.993091],
                      [0.964376, -0.237083, -0.11735]])
    R, t = look_at(-R_ref[2], 400.0)
    np.testing.assert_allclose(R, R_ref, atol=2e-6)
    np.testing.assert_array_equal(t, [0, 0, 400])


@settings(max_examples=200, deadline=None)
@given(direction, st.floats(1.0, 5000.0))
def test_look_at_properties(view_dir, distance_mm):
    R, t = look_at(view_dir, distance_mm)
    v = view_dir / np.linalg.norm(view_dir)
    assert is_rotation(R)
    np.testing.assert_allclose(-R.T @ t, distance_mm * v, atol=1e-9 * distance_mm)
    np.testing.assert_allclose(R @ (distance_mm * v) + t, 0.0, atol=1e-9 * distance_mm)
    if np.linalg.norm(v[:2]) > 1e-6:
        # object +z: horizontal component 0, pointing up (y < 0) in the image
        assert abs(R[0, 2]) < 1e-12
        assert R[1, 2] < 0


def test_look_at_batched_matches_single():
    dirs = np.random.default_rng(0).normal(size=(7, 3))
    R, t = look_at(dirs, 123.0)
    assert R.shape == (7, 3, 3) and t.shape == (7, 3)
    for i in range(7):
        Ri, ti = look_at(dirs[i], 123.0)
        np.testing.assert_array_equal(R[i], Ri)
        np.testing.assert_array_equal(t[i], ti)


def test_rot_z_sense():
    np.testing.assert_allclose(rot_z(90.0) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    assert rot_z(np.zeros((4, 5))).shape == (4, 5, 3, 3)


@settings(max_examples=100, deadline=None)
@given(direction, angle_deg, angle_deg)
def test_apply_inplane_composes_and_keeps_view(view_dir, a_deg, b_deg):
    R, t = look_at(view_dir)
    R1, t1 = apply_inplane(*apply_inplane(R, t, a_deg), b_deg)
    R2, t2 = apply_inplane(R, t, a_deg + b_deg)
    np.testing.assert_allclose(R1, R2, atol=1e-12)
    np.testing.assert_allclose(t1, t2, atol=1e-9)
    np.testing.assert_allclose(-R2.T @ t2, -R.T @ t, atol=1e-9)  # same camera centre
    np.testing.assert_allclose(R2, rot_z(-(a_deg + b_deg)) @ R, atol=1e-12)


def test_inplane_image_rotation_sense():
    # 90 deg counter-clockwise as displayed (y down): a point right of the centre goes up.
    M = inplane_image_rotation_2x3(90.0, (100.0, 50.0))
    np.testing.assert_allclose(M @ [110.0, 50.0, 1.0], [100.0, 40.0], atol=1e-12)
    np.testing.assert_allclose(M @ [100.0, 50.0, 1.0], [100.0, 50.0], atol=1e-12)


def test_inplane_image_rotation_matches_cv2_formula():
    # cv2.getRotationMatrix2D(center, angle, 1): [[a, b, (1-a)cx - b cy], [-b, a, b cx + (1-a)cy]]
    a, b = np.cos(np.deg2rad(30.0)), np.sin(np.deg2rad(30.0))
    expected = [[a, b, (1 - a) * 3.0 - b * 4.0], [-b, a, b * 3.0 + (1 - a) * 4.0]]
    np.testing.assert_allclose(inplane_image_rotation_2x3(30.0, (3.0, 4.0)), expected)


@settings(max_examples=100, deadline=None)
@given(direction, angle_deg, st.floats(50.0, 2000.0), seeds)
def test_inplane_pose_equals_image_rotation(view_dir, theta_deg, f_px, seed):
    center = (111.5, 111.5)
    K = np.array([[f_px, 0, center[0]], [0, f_px, center[1]], [0, 0, 1.0]])
    R, t = look_at(view_dir)
    X = np.random.default_rng(seed).uniform(-100, 100, (10, 3))
    uv = project(K, transform(R, t, X))
    uv_rot = project(K, transform(*apply_inplane(R, t, theta_deg), X))
    M = inplane_image_rotation_2x3(theta_deg, center)
    np.testing.assert_allclose(uv_rot, uv @ M[:, :2].T + M[:, 2], atol=1e-7)


@settings(max_examples=100, deadline=None)
@given(seeds)
def test_project_unproject_roundtrip(seed):
    rng = np.random.default_rng(seed)
    K = np.array([[rng.uniform(100, 2000), 0.3, rng.uniform(0, 700)],
                  [0, rng.uniform(100, 2000), rng.uniform(0, 500)], [0, 0, 1]])
    X = np.column_stack([rng.uniform(-500, 500, (20, 2)), rng.uniform(10, 3000, 20)])
    uv = project(K, X)
    np.testing.assert_allclose(unproject(K, uv, X[:, 2]), X, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(project(K, unproject(K, uv, X[:, 2])), uv, atol=1e-8)


def test_project_pixel_centre_convention():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    np.testing.assert_allclose(project(K, np.array([[0.0, 0.0, 1000.0]])), [[319.5, 239.5]])


def test_transform_matches_loop():
    rng = np.random.default_rng(1)
    R, t = _random_pose(rng, 3)
    X = rng.normal(size=(3, 5, 3))
    Y = transform(R, t, X)
    for i in range(3):
        np.testing.assert_allclose(Y[i], (R[i] @ X[i].T).T + t[i], atol=1e-12)
    np.testing.assert_allclose(transform(R[0], t[0], X[0]), Y[0])


@settings(max_examples=100, deadline=None)
@given(seeds)
def test_blender_pose_is_involution(seed):
    R, t = _random_pose(np.random.default_rng(seed), 4)
    Rb, tb = opencv_to_blender_pose(R, t)
    R2, t2 = opencv_to_blender_pose(Rb, tb)
    np.testing.assert_array_equal(R2, R)
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_array_equal(Rb, np.diag([1.0, -1, -1]) @ R)


@settings(max_examples=100, deadline=None)
@given(seeds, st.sampled_from([1.0, 0.001, 2.5]))
def test_blender_matrix_world_roundtrip(seed, scale):
    R, t = _random_pose(np.random.default_rng(seed), 4)
    M = blender_camera_matrix_world(R, t, scale)
    assert M.shape == (4, 4, 4)
    np.testing.assert_array_equal(M[:, 3], np.tile([0, 0, 0, 1.0], (4, 1)))
    C = -np.einsum("nji,nj->ni", R, t)
    np.testing.assert_allclose(M[:, :3, 3], C * scale, atol=1e-9)
    R2, t2 = pose_from_blender_matrix_world(M, scale)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-9)


def test_blender_camera_axes():
    R, t = look_at(np.array([0.3, -0.5, 0.8]), 400.0)
    M = blender_camera_matrix_world(R, t, 0.001)
    cam_pos = M[:3, 3]
    forward = -M[:3, 2]  # Blender cameras look down their local -z
    np.testing.assert_allclose(forward, -cam_pos / np.linalg.norm(cam_pos), atol=1e-12)
    np.testing.assert_allclose(M[:3, 1], -R[1], atol=1e-12)  # Blender +y = image up
    np.testing.assert_allclose(np.linalg.norm(cam_pos), 0.4)
    assert is_rotation(M[:3, :3])


def test_is_rotation():
    rng = np.random.default_rng(2)
    R = random_rotations(50, rng)
    assert is_rotation(R).all() and is_rotation(R).shape == (50,)
    assert not is_rotation(np.diag([1.0, 1, -1]))
    assert not is_rotation(1.01 * np.eye(3))
    assert not is_rotation(np.ones((3, 3)))


def test_random_rotations_uniform_mean():
    R = random_rotations(4000, np.random.default_rng(3))
    # The Haar mean of rotation matrices is the zero matrix.
    assert np.abs(R.mean(axis=0)).max() < 0.05
    # trace of a uniform rotation has mean 0 (angle density (1 - cos)/pi)
    assert abs(np.trace(R, axis1=1, axis2=2).mean()) < 0.05


def test_quaternion_identity_and_half_turn():
    np.testing.assert_allclose(quaternion_to_matrix(np.array([2.0, 0, 0, 0])), np.eye(3))
    np.testing.assert_allclose(quaternion_to_matrix(np.array([0.0, 0, 0, 1])),
                               np.diag([-1.0, -1, 1]), atol=1e-15)


@pytest.mark.parametrize("theta", [0.0, 10.0, 350.0])
def test_apply_inplane_broadcasts(theta):
    R, t = look_at(np.eye(3))
    R2, t2 = apply_inplane(R[:, None], t[:, None], np.array([[theta, theta + 1]]))
    assert R2.shape == (3, 2, 3, 3) and t2.shape == (3, 2, 3)
