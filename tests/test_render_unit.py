"""Renderer pieces that need no Blender: config, sources and units, shards, in-plane, camera."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_render_util import write_box

from blender_templates.config import DEFAULT_CONFIG, make_config, sampling_plan
from blender_templates.errors import InputError
from blender_templates.objects.geometry import check_fit, diameter
from blender_templates.objects.sources import discover, resolve_units
from blender_templates.scene import inplane
from blender_templates.scene.camera import BlenderIntrinsics, intrinsics_from_K
from blender_templates.templates.plan import remaining, row_keys, shard_groups
from posekit.geometry.crops import template_K
from posekit.geometry.poses import inplane_image_rotation_2x3
from posekit.geometry.sphere import ViewpointSpec, get_preset


def test_config_defaults_and_overrides():
    cfg = make_config({"samples": 12, "grey": 1})
    assert cfg["samples"] == 12 and cfg["grey"] == 1.0
    assert make_config() == make_config({}) and make_config() is not DEFAULT_CONFIG
    json.dumps(cfg)  # stored in the bank


@pytest.mark.parametrize("bad, message", [({"sampels": 3}, "did you mean samples"),
                                          ({"samples": "x"}, "expected int"),
                                          ({"engine": "eevee"}, "not one of"),
                                          ({"full_frame": 1}, "expected bool")])
def test_config_rejects_unknown_keys_and_bad_values(bad, message):
    with pytest.raises(ValueError, match=message):
        make_config(bad)


def test_sampling_plan():
    cfg = make_config()
    assert sampling_plan(cfg, 224, 224, True) == (8, True)
    assert sampling_plan(cfg, 224, 224, False) == (24, False)
    assert sampling_plan(cfg, 64, 64, True) == (28, False)
    assert sampling_plan(cfg, 64, 64, False, light_tree=False) == (44, False)
    assert sampling_plan(make_config({"samples": 5}), 224, 224, True) == (5, True)
    with pytest.raises(ValueError, match="OpenImageDenoise"):
        sampling_plan(make_config({"denoise": "on"}), 64, 64, False)


def test_discover_folder_file_builtin(tmp_path):
    write_box(tmp_path / "obj_000003.ply")
    write_box(tmp_path / "obj_000007.ply")
    (tmp_path / "models_info.json").write_text(json.dumps(
        {"3": {"diameter": 78.1, "symmetries_discrete": [list(np.eye(4).ravel())]}}))
    found = discover(str(tmp_path))
    assert [s.obj_id for s in found] == [3, 7]
    assert found[0].info["diameter"] == 78.1 and "symmetries_discrete" in found[0].symmetry
    assert [s.obj_id for s in discover(str(tmp_path), [7])] == [7]
    assert discover(str(tmp_path / "obj_000003.ply"))[0].obj_id == 3
    assert discover("builtin:torus", [9])[0].obj_id == 9
    for args, message in [(("builtin:nothing",), "unknown built-in"),
                          ((str(tmp_path / "nope.ply"),), "no such file"),
                          ((str(tmp_path), [4]), r"no mesh for object id\(s\) \[4\]"),
                          ((str(tmp_path / "models_info.json"),), "unsupported mesh format")]:
        with pytest.raises(InputError, match=message):
            discover(*args)


def test_units_inference(tmp_path):
    src = discover(str(write_box(tmp_path / "obj_000001.ply")))[0]
    assert resolve_units(src, 0.15) == "m"
    assert resolve_units(src, 15.0) == "cm"
    assert resolve_units(src, 150.0) == "mm"
    src.info = {"diameter": 150.0}
    assert resolve_units(src, 15.0) == "cm"  # models_info decides
    with pytest.raises(InputError, match="implausible units"):
        resolve_units(src, 42.0)
    src.info = {}
    with pytest.raises(InputError, match="implausible units"):
        resolve_units(src, 1e9)


def test_diameter_is_exact_for_a_box():
    v = np.array([[x, y, z] for x in (0, 3) for y in (0, 4) for z in (0, 12)], float)
    assert diameter(v) == pytest.approx(13.0)


def test_shards_are_contiguous_balanced_and_complete():
    views = get_preset("tless").views()
    total = 2 * len(views)
    for k in (1, 2, 3, 7):
        shards = [shard_groups(2, views, k, i) for i in range(k)]
        flat = [(g.obj_index, r) for s in shards for g in s for r in g.rows.tolist()]
        assert flat == [(o, r) for o in range(2) for r in range(len(views))]
        sizes = [sum(len(g.rows) for g in s) for s in shards]
        assert sum(sizes) == total and max(sizes) - min(sizes) <= 36
    with pytest.raises(ValueError, match="shard-index"):
        shard_groups(1, views, 2, 2)


def test_remaining_skips_a_committed_prefix_only():
    views = ViewpointSpec(1, "upper", 4).views()
    groups = shard_groups(2, views, 1, 0)
    done = set(row_keys(1, views, groups[0].rows)) | set(row_keys(1, views, groups[1].rows[:3]))
    left, skipped = remaining(groups, [1, 2], views, done)
    assert skipped == 7 and left[0].rows.tolist() == [7]
    assert sum(len(g.rows) for g in left) == 2 * len(views) - 7
    with pytest.raises(ValueError, match="prefix"):
        remaining(groups, [1, 2], views, set(row_keys(1, views, groups[1].rows)))


def K_from_intrinsics(p: BlenderIntrinsics) -> np.ndarray:
    """Inverse of :func:`intrinsics_from_K` (documents the model Blender's camera follows)."""
    fx = p.width * p.lens_mm / p.sensor_width_mm
    fy = fx * p.pixel_aspect_x / p.pixel_aspect_y
    cx = (p.width - 1) / 2.0 - p.shift_x * p.width
    cy = (p.height - 1) / 2.0 + p.shift_y * p.width * p.pixel_aspect_x / p.pixel_aspect_y
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def test_camera_intrinsics_round_trip():
    for K, w, h in [(template_K(224), 224, 224),
                    (np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]]),
                     640, 480),
                    (np.array([[900.0, 0, 100.0], [0, 800.0, 400.0], [0, 0, 1]]), 300, 500)]:
        p = intrinsics_from_K(K, w, h)
        assert min(p.pixel_aspect_x, p.pixel_aspect_y) == 1.0
        np.testing.assert_allclose(K_from_intrinsics(p), K, atol=1e-9)
    assert intrinsics_from_K(template_K(64), 64, 64).shift_x == 0.0


def _disc(size, centre, radius):
    v, u = np.mgrid[:size, :size]
    return ((u - centre[0]) ** 2 + (v - centre[1]) ** 2 <= radius ** 2).astype(np.float32)


def test_inplane_rotation_sense_matches_the_contract():
    size = 33
    K = template_K(size)
    c = K[0, 2]
    canvas = inplane.canvas_for(K, size, size)
    assert canvas.width >= size * np.sqrt(2) and canvas.K[0, 2] == c + canvas.pad_left
    # A blob right of the centre, on the canvas; after theta = 90 deg (CCW as displayed, y down)
    # it must be above the centre, where inplane_image_rotation_2x3 sends it.
    blob = _disc(canvas.width, (canvas.K[0, 2] + 10, canvas.K[1, 2]), 2.5)
    rgba = np.repeat(blob[..., None], 4, axis=-1)
    depth = blob * 400.0
    out_rgba, out_depth = inplane.rotate(rgba, depth, 90.0, canvas, K, size, size)
    ys, xs = np.nonzero(out_rgba[..., 3] > 0.5)
    expected = inplane_image_rotation_2x3(90.0, (c, c)) @ [c + 10, c, 1.0]
    np.testing.assert_allclose([xs.mean(), ys.mean()], expected, atol=1e-6)
    assert set(np.unique(out_depth)) <= {0.0, 400.0}
    crop, _ = inplane.crop_center(rgba, depth, canvas, size, size)
    same, _ = inplane.rotate(rgba, depth, 0.0, canvas, K, size, size)
    np.testing.assert_allclose(crop, same, atol=1e-6)


def test_depth_fill_takes_the_nearest_3x3_minimum_also_at_the_border():
    from blender_templates.scene.outputs import _fill_missing

    depth = np.zeros((5, 6), np.float32)
    depth[0, 1], depth[1, 1], depth[4, 5] = 500.0, 400.0, 700.0
    need = np.zeros((5, 6), bool)
    need[0, 0] = need[2, 2] = need[3, 5] = True  # corner, interior, edge
    out = _fill_missing(depth, need, iterations=1)
    assert out.dtype == np.float32
    assert (out[0, 0], out[2, 2], out[3, 5]) == (400.0, 400.0, 700.0)
    out[[0, 2, 3], [0, 2, 5]] = 0
    np.testing.assert_array_equal(out, depth)  # nothing else changed
    far = np.zeros((5, 6), bool)
    far[0, 5] = True  # no depth in its 3x3 window, and its neighbours are not to be filled
    assert _fill_missing(depth, far, iterations=3)[0, 5] == 0
    # no depth anywhere: stays 0 (an image border of FLT_MAX would have "filled" it)
    assert _fill_missing(np.zeros((3, 3), np.float32), np.ones((3, 3), bool)).max() == 0


def test_check_fit_flags_large_and_off_centre_objects():
    views = get_preset("lm").views()
    K = template_K(64)
    small = np.random.default_rng(0).uniform(-40, 40, (500, 3))
    fit = check_fit(small, views.R_m2c[:20], views.t_m2c[:20], K, 64, 64)
    assert fit.outside_fraction.max() == 0 and not fit.origin_off.any()
    assert check_fit(small * 10, views.R_m2c[:20], views.t_m2c[:20], K, 64, 64) \
        .outside_fraction.max() > 0.5
    assert check_fit(small + [0, 0, 90], views.R_m2c[:20], views.t_m2c[:20], K, 64, 64) \
        .origin_off.any()


def test_non_finite_vertices_ascii_and_binary_ply(tmp_path):
    from blender_templates.objects.sources import non_finite_vertices

    v = np.array([[0, 0, 0], [1, np.nan, 0], [0, 1, np.inf]], np.float32)
    header = (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
              b"property float y\nproperty float z\nproperty uchar red\nelement face 1\n"
              b"property list uchar int vertex_indices\nend_header\n")
    rows = np.zeros(3, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1")])
    rows["x"], rows["y"], rows["z"] = v.T
    face = np.array([3], "u1").tobytes() + np.array([0, 1, 2], "<i4").tobytes()
    binary = tmp_path / "b.ply"
    binary.write_bytes(header + rows.tobytes() + face)
    assert non_finite_vertices(binary) == 2
    from test_render_util import write_ply

    assert non_finite_vertices(write_ply(tmp_path / "a.ply", v, [(0, 1, 2)])) == 2
    obj = tmp_path / "m.obj"
    obj.write_text("v 0 0 0\nv 1 nan 0\nv 0 1 0\nf 1 2 3\n")
    assert non_finite_vertices(obj) == 1
