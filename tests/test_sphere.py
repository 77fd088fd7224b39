"""Icosphere construction, hemisphere filters, viewpoint presets and nearest-view search."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from posekit.geometry.pose_error import view_dir_from_pose
from posekit.geometry.poses import is_rotation
from posekit.geometry.sphere import (
    PRESETS,
    ViewpointSpec,
    get_preset,
    icosphere,
    icosphere_faces,
    nearest_neighbour_spacing_deg,
    nearest_view,
    reference_lm_1542_views,
    select_views,
    view_directions,
)

EPS = 1e-9


@pytest.mark.parametrize("level", range(5))
def test_vertex_count_and_unit_norm(level):
    v = icosphere(level)
    assert v.shape == (10 * 4**level + 2, 3)
    assert v.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-15)
    assert icosphere_faces(level).shape == (20 * 4**level, 3)


@pytest.mark.parametrize("level", range(4))
def test_lower_level_is_exact_prefix(level):
    coarse, fine = icosphere(level), icosphere(level + 1)
    assert np.array_equal(coarse, fine[: len(coarse)])


def test_base_icosahedron_orientation():
    v = icosphere(0)
    np.testing.assert_array_equal(v[0], [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(v[11], [0.0, 0.0, -1.0])
    az = np.rad2deg(np.arctan2(v[:, 1], v[:, 0])) % 360.0
    np.testing.assert_allclose(v[1:6, 2], 1 / np.sqrt(5), atol=1e-15)
    np.testing.assert_allclose(v[6:11, 2], -1 / np.sqrt(5), atol=1e-15)
    # the reference's LINEMOD orientation: upper ring at 36 + 72 k, lower ring at 72 k deg
    np.testing.assert_allclose(np.sort(az[1:6]), 36.0 + 72.0 * np.arange(5), atol=1e-6)
    np.testing.assert_allclose(np.sort((az[6:11] + 1e-9) % 360.0), 72.0 * np.arange(5),
                               atol=1e-6)
    assert not np.any(np.signbit(v) & (v == 0))  # no negative zeros at the poles


@pytest.mark.parametrize("level", range(4))
def test_vertices_distinct_and_centrally_symmetric(level):
    v = icosphere(level)
    _, angle = nearest_view(v, -v)
    assert angle.max() < 1e-6  # -v is also a vertex
    assert nearest_neighbour_spacing_deg(v).min() > 1.0


def test_faces_are_outward_triangles():
    v, f = icosphere(2), icosphere_faces(2)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    normal = np.cross(b - a, c - a)
    assert np.all(np.sum(normal * (a + b + c), axis=1) > 0)


def test_cached_and_read_only():
    assert icosphere(3) is icosphere(3)
    with pytest.raises(ValueError):
        icosphere(3)[0, 0] = 2.0


@pytest.mark.parametrize(
    "level, n, upper, equator, no_equator",
    [(3, 642, 301, 40, 602), (4, 2562, 1241, 80, 2482)],
)
def test_hemisphere_counts(level, n, upper, equator, no_equator):
    z = icosphere(level)[:, 2]
    assert len(select_views(level, "full")) == n
    assert len(select_views(level, "upper")) == upper
    assert len(select_views(level, "no-equator")) == no_equator
    assert np.sum(np.abs(z) <= EPS) == equator
    # equator vertices are exactly 0, far from any threshold
    assert np.all((np.abs(z) == 0.0) | (np.abs(z) > 1e-3))


def test_select_views_dtype_and_content():
    ids = select_views(3, "upper")
    assert ids.dtype == np.int32
    assert np.all(np.diff(ids) > 0)
    assert np.all(icosphere(3)[ids, 2] > 0)


@pytest.mark.parametrize("level, spacing", [(3, 8.1), (4, 4.1)])
def test_mean_nearest_neighbour_spacing(level, spacing):
    assert abs(nearest_neighbour_spacing_deg(icosphere(level)).mean() - spacing) < 0.05


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="'south'"):
        select_views(3, "south")
    with pytest.raises(ValueError, match="level"):
        icosphere(-1)
    with pytest.raises(ValueError, match="level"):
        icosphere(2.0)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "name, count", [("lm", 301), ("lm-train", 1241), ("tless", 21672), ("tless-dense", 92232)]
)
def test_preset_counts(name, count):
    spec = get_preset(name)
    views = spec.views()
    assert len(views) == len(spec) == count
    assert views.R_m2c.shape == (count, 3, 3) and views.t_m2c.shape == (count, 3)
    assert views.view_dir.shape == (count, 3)
    assert views.view_id.dtype == np.int32 and views.inplane_deg.dtype == np.float64
    assert np.all(views.level == spec.level)


def test_tless_order_is_view_major_inplane_minor():
    views = get_preset("tless").views()
    ids = select_views(3, "upper+mirror")
    np.testing.assert_array_equal(views.view_id, np.repeat(ids, 36))
    np.testing.assert_array_equal(views.inplane_deg[:36], 10.0 * np.arange(36))
    np.testing.assert_array_equal(views.inplane_deg, np.tile(10.0 * np.arange(36), len(ids)))
    np.testing.assert_array_equal(views.view_dir, view_directions(3, views.view_id))


def test_upper_plus_mirror_is_the_upper_half_and_its_reflection():
    upper = select_views(3, "upper")
    ids = select_views(3, "upper+mirror")
    assert len(ids) == 602 and len(np.unique(ids)) == 602
    np.testing.assert_array_equal(ids[:301], upper)
    np.testing.assert_array_equal(ids[301:], 642 + upper)
    dirs = view_directions(3, ids)
    np.testing.assert_array_equal(dirs[301:], dirs[:301] * [1, 1, -1])
    assert (dirs[:301, 2] > 0).all() and (dirs[301:, 2] < 0).all()
    # the same count as the true icosphere filter, but a different set below the equator
    no_eq = icosphere(3)[select_views(3, "no-equator")]
    assert nearest_view(no_eq, dirs)[1].max() > 5.0
    with pytest.raises(ValueError, match=r"view ids must lie in \[0, 1284\)"):
        view_directions(3, [1284])


def test_template_poses_are_consistent():
    views = get_preset("tless").views()
    assert np.all(is_rotation(views.R_m2c))
    np.testing.assert_allclose(views.t_m2c, np.tile([0.0, 0.0, 400.0], (len(views), 1)))
    np.testing.assert_allclose(view_dir_from_pose(views.R_m2c, views.t_m2c), views.view_dir,
                               atol=1e-12)
    # same base view, in-plane 0: identical to the "lm" base pose
    lm = ViewpointSpec(3, "upper+mirror").views()
    np.testing.assert_allclose(views.R_m2c[::36], lm.R_m2c, atol=1e-15)


def test_distance_is_used():
    views = ViewpointSpec(2, "full", 2, distance_mm=650.0).views()
    np.testing.assert_allclose(np.linalg.norm(views.t_m2c, axis=1), 650.0)


def test_get_preset_errors_list_names():
    with pytest.raises(ValueError, match="tless-dense"):
        get_preset("nope")
    assert set(PRESETS) == {"lm", "lm-train", "tless", "tless-dense"}


@pytest.mark.parametrize(
    "kwargs",
    [dict(level=-1, hemisphere="upper"), dict(level=3, hemisphere="top"),
     dict(level=3, hemisphere="upper", inplane_steps=0),
     dict(level=3, hemisphere="upper", distance_mm=-5.0),
     dict(level=3, hemisphere="upper", distance_mm=float("nan")),
     dict(level=3, hemisphere="upper", distance_mm="400")],
)
def test_spec_validation(kwargs):
    with pytest.raises(ValueError):
        ViewpointSpec(**kwargs)


def test_spec_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        get_preset("lm").level = 2  # type: ignore[misc]


def test_reference_1542_set():
    views = reference_lm_1542_views()
    assert len(views) == 1542
    np.testing.assert_array_equal(views.level[:301], 3)
    np.testing.assert_array_equal(views.level[301:], 4)
    np.testing.assert_array_equal(views.R_m2c[:301], get_preset("lm").views().R_m2c)
    np.testing.assert_array_equal(views.R_m2c[301:], get_preset("lm-train").views().R_m2c)
    assert len(np.unique(views.view_dir, axis=0)) == 1241
    keys = set(zip(views.level.tolist(), views.view_id.tolist(), strict=True))
    assert len(keys) == 1542


unit_vectors = arrays(np.float64, (20, 3), elements=st.floats(-1, 1)).filter(
    lambda a: np.all(np.linalg.norm(a, axis=1) > 1e-3))


@settings(max_examples=100, deadline=None)
@given(unit_vectors)
def test_nearest_view_matches_brute_force(queries):
    bank = icosphere(2)
    idx, angle = nearest_view(bank, queries, chunk=7)
    q = queries / np.linalg.norm(queries, axis=1, keepdims=True)
    all_angles = np.rad2deg(np.arccos(np.clip(q @ bank.T, -1, 1)))
    np.testing.assert_allclose(angle, all_angles.min(axis=1), atol=1e-5)
    np.testing.assert_allclose(all_angles[np.arange(len(q)), idx], angle, atol=1e-5)
    assert idx.dtype == np.int64


def test_nearest_view_of_bank_is_itself():
    bank = icosphere(3)
    idx, angle = nearest_view(bank, bank)
    np.testing.assert_array_equal(idx, np.arange(len(bank)))
    assert angle.max() < 1e-6
    idx1, angle1 = nearest_view(bank, np.array([0.0, 0.0, 5.0]))
    assert idx1.shape == (1,) and idx1[0] == 0 and angle1[0] == 0.0
