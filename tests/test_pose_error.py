"""Viewpoint and rotation errors, with BOP-style symmetries; hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from posekit.geometry.pose_error import (
    angle_deg,
    axis_angle_matrix,
    geodesic_deg,
    rotation_error_sym_deg,
    symmetry_transforms,
    view_dir_from_pose,
    view_error_sym_deg,
    viewpoint_error_deg,
)
from posekit.geometry.poses import apply_inplane, is_rotation, look_at, random_rotations, rot_z

SYM_Z_CONT = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
SYM_Z_180 = {"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}
# cylinder: continuous about z plus a half-turn about x (translation 5 mm is ignored)
SYM_CYL = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
           "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 5, 0, 0, 0, 1]]}

elev = st.floats(-89.0, 89.0)
azim = st.floats(-360.0, 360.0)


def dir_deg(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    e, a = np.deg2rad(elevation_deg), np.deg2rad(azimuth_deg)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def pose_deg(elevation_deg: float, azimuth_deg: float, inplane_deg: float = 0.0):
    return apply_inplane(*look_at(dir_deg(elevation_deg, azimuth_deg)), inplane_deg)


def err(pred, gt, sym=None) -> float:
    return float(viewpoint_error_deg(*pose_deg(*pred), *pose_deg(*gt), sym=sym))


def test_angle_deg_basic():
    assert angle_deg([1, 0, 0], [0, 2, 0]) == pytest.approx(90.0)
    assert angle_deg([1, 0, 0], [-1, 0, 0]) == pytest.approx(180.0)
    assert angle_deg([0.3, 0.4, 0.5], [0.3, 0.4, 0.5]) == 0.0
    out = angle_deg(np.eye(3)[:, None], np.eye(3)[None])
    np.testing.assert_allclose(out, 90.0 * (1 - np.eye(3)))


def test_angle_deg_broadcasts_and_ignores_length():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(5, 3)), rng.normal(size=(7, 3))
    out = angle_deg(a[:, None], b[None])
    assert out.shape == (5, 7)
    unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)  # noqa: E731
    cos = np.clip(unit(a) @ unit(b).T, -1.0, 1.0)
    np.testing.assert_allclose(out, np.rad2deg(np.arccos(cos)), atol=1e-9)
    np.testing.assert_allclose(angle_deg(a[:, None] * 1e3, b[None] * 1e-3), out, atol=1e-12)
    assert angle_deg(np.zeros(3), [1, 0, 0]) == 0.0


def _perpendicular_pair(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A unit vector u along ``axis`` and a unit w perpendicular to it."""
    u = axis / np.linalg.norm(axis)
    w = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    return u, w / np.linalg.norm(w)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3)
       .filter(lambda v: np.linalg.norm(v) > 0.1),
       st.floats(1e-9, 1e-4), st.booleans())
def test_angle_deg_accurate_near_0_and_180(axis, eps_rad, opposite):
    """Directions eps apart (or 180 deg - eps): angle_deg keeps at least 6 digits of eps."""
    u, w = _perpendicular_pair(np.asarray(axis))
    v = np.cos(eps_rad) * u + np.sin(eps_rad) * w
    if opposite:  # v at 180 deg - eps from -u's antipode, i.e. the angle to -u is pi - eps
        u = -u
    got = angle_deg(u, v)
    off_deg = 180.0 - got if opposite else got
    assert off_deg == pytest.approx(np.rad2deg(eps_rad), rel=1e-6)


@pytest.mark.parametrize("eps_rad, arccos_rel_err", [(1e-7, 1e-4), (1e-8, 0.1)])
def test_arccos_loses_what_angle_deg_keeps(eps_rad, arccos_rel_err):
    """The cosine of eps rounds to 1 - eps^2 / 2 +- 1e-16: arccos is off by 4e-4 of the angle
    at 1e-7 rad and by tens of percent at 1e-8 rad; angle_deg by 1e-9 or less."""
    u, v = np.array([1.0, 0.0, 0.0]), np.array([np.cos(eps_rad), np.sin(eps_rad), 0.0])
    want = np.rad2deg(eps_rad)
    assert float(angle_deg(u, v)) == pytest.approx(want, rel=1e-9)
    assert 180.0 - float(angle_deg(u, -v)) == pytest.approx(want, rel=1e-6)
    arccos = np.rad2deg(np.arccos(np.clip(u @ v, -1.0, 1.0)))
    assert abs(arccos - want) > arccos_rel_err * want


def test_view_dir_from_pose_roundtrip():
    v = np.random.default_rng(0).normal(size=(10, 3))
    R, t = look_at(v, 321.0)
    np.testing.assert_allclose(view_dir_from_pose(R, t), v / np.linalg.norm(v, axis=1)[:, None],
                               atol=1e-12)


@pytest.mark.parametrize("theta", [0.0, 1e-6, 0.5, 45.0, 179.0, 180.0])
def test_geodesic_of_z_rotation(theta):
    assert geodesic_deg(np.eye(3), rot_z(theta)) == pytest.approx(theta, abs=1e-9)


def test_geodesic_batched_and_symmetric():
    rng = np.random.default_rng(1)
    A, B = random_rotations(20, rng), random_rotations(20, rng)
    np.testing.assert_allclose(geodesic_deg(A, B), geodesic_deg(B, A), atol=1e-9)
    np.testing.assert_allclose(geodesic_deg(A, A), 0.0, atol=1e-9)
    np.testing.assert_allclose(geodesic_deg(A, A @ rot_z(30.0)), 30.0, atol=1e-9)


# --- hand-computed viewpoint errors -------------------------------------------------------

def test_no_symmetry_azimuth_on_equator():
    assert err((0, 10), (0, 50)) == pytest.approx(40.0)


def test_no_symmetry_along_circle_of_latitude():
    # elevation 60, azimuth difference 90: cos = sin^2 60 + cos^2 60 cos 90 = 0.75
    assert err((60, 0), (60, 90)) == pytest.approx(np.rad2deg(np.arccos(0.75)))
    assert err((60, 0), (60, 90)) == pytest.approx(41.40962211, abs=1e-7)


def test_inplane_is_ignored():
    assert err((30, 20, 0), (30, 20, 137)) == pytest.approx(0.0, abs=1e-9)
    assert err((30, 20, 90), (50, 20, 0)) == pytest.approx(20.0)


def test_continuous_z_same_elevation_is_zero():
    assert err((30, 0), (30, 123), SYM_Z_CONT) == pytest.approx(0.0, abs=1e-9)
    assert err((60, 0), (60, 90), SYM_Z_CONT) == pytest.approx(0.0, abs=1e-9)


def test_symmetric_object_still_has_elevation_error():
    # The reference compared a vector with itself here and always reported 0.
    assert err((30, 0), (50, 0), SYM_Z_CONT) == pytest.approx(20.0)
    assert err((30, 10), (50, 200), SYM_Z_CONT) == pytest.approx(20.0)
    assert err((30, 0), (50, 0), SYM_Z_180) == pytest.approx(20.0)
    assert err((-10, 0), (80, 77), SYM_Z_CONT) == pytest.approx(90.0)


def test_discrete_half_turn_about_z():
    assert err((30, 10), (30, 190), SYM_Z_180) == pytest.approx(0.0, abs=1e-9)
    assert err((30, 10), (30, 190)) == pytest.approx(120.0)  # 180 - 2 * 30
    assert err((0, 10), (0, 100), SYM_Z_180) == pytest.approx(90.0)
    assert err((0, 10), (0, 170), SYM_Z_180) == pytest.approx(20.0)
    assert err((0, 10), (0, 50), SYM_Z_180) == pytest.approx(40.0)
    assert err((30, 0), (50, 180), SYM_Z_180) == pytest.approx(20.0)


def test_cylinder_flip_symmetry():
    assert err((30, 0), (-30, 77), SYM_CYL) == pytest.approx(0.0, abs=1e-9)
    assert err((30, 0), (-50, 0), SYM_CYL) == pytest.approx(20.0)


def _brute_force(v_pred, v_gt, sym, steps):
    S = symmetry_transforms(sym, steps)
    v_gt_s = np.einsum("kji,j->ki", S, v_gt)  # S.T @ v_gt: view dirs of R_gt @ S
    return angle_deg(v_pred, v_gt_s).min()


@settings(max_examples=60, deadline=None)
@given(elev, azim, elev, azim, st.sampled_from([SYM_Z_CONT, SYM_CYL, SYM_Z_180, None]))
def test_closed_form_matches_discretised(e1, a1, e2, a2, sym):
    v_pred, v_gt = dir_deg(e1, a1), dir_deg(e2, a2)
    closed = float(view_error_sym_deg(v_pred, v_gt, sym))
    brute = _brute_force(v_pred, v_gt, sym, 720)
    # discretisation can only overestimate, by at most half a step (0.25 deg) times cos(elev)
    assert closed <= brute + 1e-7
    assert brute <= closed + 0.25 + 1e-7


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_viewpoint_error_invariant_to_symmetry_of_gt(seed):
    rng = np.random.default_rng(seed)
    R_p, R_g = random_rotations(2, rng)
    t_p, t_g = rng.uniform(-100, 100, 3) + [0, 0, 800], rng.uniform(-100, 100, 3) + [0, 0, 800]
    S = axis_angle_matrix([0, 0, 1], rng.uniform(0, 2 * np.pi))
    e1 = viewpoint_error_deg(R_p, t_p, R_g, t_g, SYM_Z_CONT)
    e2 = viewpoint_error_deg(R_p, t_p, R_g @ S, t_g, SYM_Z_CONT)
    assert e1 == pytest.approx(e2, abs=1e-7)
    assert viewpoint_error_deg(R_p, t_p, R_g, t_g) >= e1 - 1e-9


def test_viewpoint_error_batched():
    R1, t1 = look_at(np.random.default_rng(4).normal(size=(6, 3)))
    R2, t2 = look_at(np.random.default_rng(5).normal(size=(6, 3)))
    out = viewpoint_error_deg(R1, t1, R2, t2, SYM_CYL)
    assert out.shape == (6,)
    for i in range(6):
        assert out[i] == pytest.approx(viewpoint_error_deg(R1[i], t1[i], R2[i], t2[i], SYM_CYL))


# --- symmetry transformations and rotation error ------------------------------------------

def test_symmetry_transforms_counts():
    assert np.array_equal(symmetry_transforms(None), np.eye(3)[None])
    assert np.array_equal(symmetry_transforms({}), np.eye(3)[None])
    assert symmetry_transforms(SYM_Z_180).shape == (2, 3, 3)
    S = symmetry_transforms(SYM_Z_CONT, 360)
    assert S.shape == (360, 3, 3)
    np.testing.assert_allclose(S[0], np.eye(3))
    np.testing.assert_allclose(S[90], rot_z(90.0), atol=1e-12)
    np.testing.assert_allclose(S @ [0, 0, 1.0], np.tile([0, 0, 1.0], (360, 1)), atol=1e-12)
    S_cyl = symmetry_transforms(SYM_CYL, 36)
    assert S_cyl.shape == (72, 3, 3) and is_rotation(S_cyl).all()
    # BOP order: R_cont @ R_disc, continuous index major
    np.testing.assert_allclose(S_cyl[3], rot_z(10.0) @ np.diag([1.0, -1, -1]), atol=1e-12)


def test_symmetry_transforms_rejects_bad_steps():
    with pytest.raises(ValueError, match="continuous_steps"):
        symmetry_transforms(SYM_Z_CONT, 0)


def test_axis_angle_matrix():
    np.testing.assert_allclose(axis_angle_matrix([0, 0, 2], np.pi / 2), rot_z(90.0), atol=1e-15)
    R = axis_angle_matrix([1, 2, 3], 0.7)
    assert is_rotation(R)
    np.testing.assert_allclose(R @ np.array([1, 2, 3.0]), [1, 2, 3.0], atol=1e-12)


def test_rotation_error_sym():
    R_gt = random_rotations(5, np.random.default_rng(6))
    np.testing.assert_allclose(rotation_error_sym_deg(R_gt @ rot_z(180.0), R_gt, SYM_Z_180), 0.0,
                               atol=1e-6)
    np.testing.assert_allclose(rotation_error_sym_deg(R_gt @ rot_z(180.0), R_gt), 180.0,
                               atol=1e-6)
    e = rotation_error_sym_deg(R_gt @ rot_z(37.3), R_gt, SYM_Z_CONT)
    assert e.shape == (5,) and np.all(e <= 0.5 + 1e-9)
    R_x = axis_angle_matrix([1, 0, 0], np.deg2rad(12.0))
    np.testing.assert_allclose(rotation_error_sym_deg(R_gt @ R_x, R_gt, SYM_Z_CONT), 12.0,
                               atol=1e-6)
    np.testing.assert_allclose(rotation_error_sym_deg(R_gt @ R_x, R_gt), geodesic_deg(R_gt @ R_x,
                               R_gt), atol=1e-12)
