"""Interoperability with the reference implementation's predefined viewpoint files.

Files (float64 (N, 4, 4), object-to-camera, OpenCV, mm) under
``../shared/reference/template_pose_viewpoints/`` relative to the repository root; skipped when
absent. Relationships asserted below (Q = rotation by 180 deg about the object's z axis):

* Rotations follow exactly our look-at convention (world up +z, camera x = object -x at the
  poles): ``look_at(ref_dir) == R_ref`` to 1e-7; every distance is 400 mm. Directions carry
  about 5e-4 deg of noise (chord ~9e-6), hence the 1e-5 set tolerance.
* ``half_sphere_level2.npy`` (LINEMOD test, 301) and ``half_sphere_level2_and_level3.npy``
  (LINEMOD train, 301 + 1241) equal our "lm" and "lm" + "lm-train" sets, rotations included.
* ``sphere_level2.npy`` (T-LESS, 602) equals our "tless" base views (the 301 upper views and
  their mirror images through the xy plane; not the icosphere without its equator).
* ``sphere_level3.npy`` (2562) is our level-4 sphere turned by Q, in another convention: its
  translation column is the unit camera z axis (``-view_dir``) and its rotations carry an extra
  180 deg in-plane turn, ``R_ref = Rz(180) @ look_at(view_dir)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from posekit.geometry.pose_error import view_dir_from_pose
from posekit.geometry.poses import apply_inplane, look_at, rot_z
from posekit.geometry.sphere import (
    ViewpointSpec,
    get_preset,
    icosphere,
    nearest_view,
    reference_lm_1542_views,
    select_views,
)

REF_DIR = (Path(__file__).resolve().parents[1].parent / "shared" / "reference"
           / "template_pose_viewpoints")
Q = rot_z(180.0)
LEVEL2_FILES = {"half_sphere_level2.npy": 301, "sphere_level2.npy": 602,
                "half_sphere_level2_and_level3.npy": 1542}
SET_TOL = 1e-5  # chord distance


def _load(name: str) -> np.ndarray:
    path = REF_DIR / name
    if not path.is_file():
        pytest.skip(f"reference viewpoint file {path} not available")
    return np.load(path)


def _ref_dirs(poses: np.ndarray) -> np.ndarray:
    return view_dir_from_pose(poses[:, :3, :3], poses[:, :3, 3])


def _match(ours: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Index into ``ref`` of each of ``ours``; asserts the two are the same set (a bijection)."""
    assert len(ours) == len(ref)
    i, _ = nearest_view(ref, ours)
    j, _ = nearest_view(ours, ref)
    assert np.linalg.norm(ours - ref[i], axis=1).max() < SET_TOL
    assert np.linalg.norm(ref - ours[j], axis=1).max() < SET_TOL
    assert len(np.unique(i)) == len(ours)
    return i


@pytest.mark.parametrize("name, count", LEVEL2_FILES.items())
def test_level2_files_are_lookat_poses_at_400mm(name, count):
    poses = _load(name)
    assert poses.shape == (count, 4, 4) and poses.dtype == np.float64
    np.testing.assert_array_equal(poses[:, 3], np.tile([0, 0, 0, 1.0], (count, 1)))
    np.testing.assert_array_equal(poses[:, :3, 3], np.tile([0, 0, 400.0], (count, 1)))
    R_ours, _ = look_at(_ref_dirs(poses))
    np.testing.assert_allclose(R_ours, poses[:, :3, :3], atol=1e-7)


def test_lm_301_equals_reference_with_rotations():
    poses = _load("half_sphere_level2.npy")
    views = get_preset("lm").views()
    i = _match(views.view_dir, _ref_dirs(poses))
    np.testing.assert_allclose(poses[i, :3, :3], views.R_m2c, atol=1e-4)
    np.testing.assert_allclose(poses[i, :3, 3], views.t_m2c, atol=1e-9)


def test_lm_1542_equals_reference_as_lm_then_lm_train():
    poses = _load("half_sphere_level2_and_level3.npy")
    np.testing.assert_array_equal(poses[:301], _load("half_sphere_level2.npy"))
    ref = _ref_dirs(poses)
    views = reference_lm_1542_views()
    assert len(views) == 1542
    for part in (slice(0, 301), slice(301, None)):
        i = _match(views.view_dir[part], ref[part])
        np.testing.assert_allclose(poses[part][i, :3, :3], views.R_m2c[part], atol=1e-4)
    # as a set it holds 1241 directions: lm-train contains lm
    i, angle = nearest_view(ref[301:], ref[:301])
    assert angle.max() < 1e-3 and len(np.unique(i)) == 301


def test_tless_602_equals_reference():
    poses = _load("sphere_level2.npy")
    np.testing.assert_array_equal(poses[:301], _load("half_sphere_level2.npy"))
    views = get_preset("tless").views()
    base = views.inplane_deg == 0
    assert base.sum() == 602
    i = _match(views.view_dir[base], _ref_dirs(poses))
    np.testing.assert_allclose(poses[i, :3, :3], views.R_m2c[base], atol=1e-4)
    # the true icosphere filter has the same count but another lower half
    no_eq = ViewpointSpec(3, "no-equator").views().view_dir
    assert len(no_eq) == 602 and nearest_view(_ref_dirs(poses), no_eq)[1].max() > 5.0


def test_sphere_level3_is_our_level4_turned_and_in_another_convention():
    poses = _load("sphere_level3.npy")
    assert poses.shape == (2562, 4, 4)
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0, atol=1e-7)
    np.testing.assert_allclose(t, R[:, 2], atol=1e-7)  # "translation" = camera z axis
    view_dir = -t
    ours = icosphere(4)[select_views(4, "full")]
    i = _match(ours @ Q.T, view_dir)
    R_expected, _ = apply_inplane(*look_at(view_dir), 180.0)
    np.testing.assert_allclose(R, R_expected, atol=1e-6)
    assert len(i) == 2562
