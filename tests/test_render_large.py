"""Objects larger than the virtual box (LINEMOD iron 278 mm, lamp 283 mm at the
200 mm box) are rendered clipped, like their query crops, and recorded in the bank; only real
mistakes are refused, each with its own message; a refusal after committed rows keeps
OUT.partial for --resume. Checks of fit.py without bpy, then tiny real Cycles renders (32-64 px,
6 views, 4 samples)."""

from __future__ import annotations

import numpy as np
import pytest
from test_render_util import box_mesh, iou, needs_bpy, validate, write_box, write_ply

from blender_templates.config import LINEMOD_K, make_config
from blender_templates.errors import InputError
from blender_templates.templates.fit import Camera, check_object
from posekit.geometry.crops import template_K, virtual_box_crop
from posekit.geometry.sphere import ViewpointSpec, get_preset, icosphere, icosphere_faces
from template_bank import load_bank
from template_bank.lock import lock_path

TINY = ["--preset", "custom", "--level", "0", "--hemisphere", "upper", "--samples", "4",
        "--quiet"]


def _crop_camera(size=64, distance=400.0, box=200.0):
    return Camera(template_K(size, distance, box), size, size, distance)


def _ellipsoid(semi_mm, level=3):
    return icosphere(level) * np.asarray(semi_mm, np.float64)


def _box_surface(size_mm):
    """Points on the surface of a box centred on the origin (a worst case: mass in the corners)."""
    d = icosphere(4)
    return d / np.abs(d).max(axis=1, keepdims=True) * np.asarray(size_mm) / 2


def _check(vertices, camera=None, views=None, **cfg):
    views = views if views is not None else get_preset("lm").views()
    return check_object("obj 9 (test)", vertices, 2 * np.linalg.norm(vertices, axis=1).max(),
                        views, camera or _crop_camera(), make_config(cfg))


# ------------------------------------------------------------------ fit.py, no bpy
@pytest.mark.parametrize("vertices", [
    _box_surface([258.2, 118.5, 141.1]),  # LM iron's bounding box (models_info)
    _box_surface([203.1, 117.8, 213.1]),  # LM lamp's
    _ellipsoid([139.0, 59.0, 70.0]),  # an iron-like 278 mm object
    _ellipsoid([120.0, 120.0, 120.0]),  # a 240 mm ball
], ids=["iron-box", "lamp-box", "iron-ellipsoid", "ball-240"])
def test_objects_up_to_the_lm_iron_and_lamp_render_clipped_at_the_200mm_box(vertices):
    for size in (64, 224):
        record = _check(vertices, _crop_camera(size))
        assert record is not None and record["templates"] == 301
        assert 0 < record["templates_clipped"] <= 301 and record["max_overflow_px"] > 0
        assert record["clipped_fraction"] == round(record["templates_clipped"] / 301, 4)
        assert 0.1 < record["worst_outside_fraction"] < 0.6  # far from the 90 % limit


def test_an_object_inside_the_box_has_no_clipping_record():
    assert _check(_ellipsoid([60.0, 40.0, 30.0])) is None


@pytest.mark.parametrize("scale, expected", [
    (10.0, "wrong units? the object is 2800 mm across, 14.0 times the 200 mm virtual box "
           "(limit 5)"),
    (0.03, "wrong units? the object is 8.4 mm across, 0.042 times the 200 mm virtual box "
           "(limit 0.05; 2.7 px in the 64x64 image): a mesh in metres or cm read as mm"),
])
def test_a_diameter_out_of_proportion_to_the_box_is_a_units_mistake(scale, expected):
    with pytest.raises(InputError) as err:
        _check(_ellipsoid([140.0, 60.0, 70.0]) * scale)
    assert str(err.value).startswith("obj 9 (test): ") and expected in str(err.value)
    assert "pass the right --units" in str(err.value)


def test_nearly_everything_outside_in_every_view_is_refused():
    far = ViewpointSpec(1, "upper", 1, 2000.0).views()  # a 900 mm shell, 4.5 box sides, 2 m
    with pytest.raises(InputError, match=r"obj 9 \(test\): nearly all of the object is outside "
                                         r"the 64x64 image in every view: even in its best one "
                                         r"\(view_id \d+\) 9\d% of its vertices"):
        _check(_ellipsoid([450.0] * 3), _crop_camera(64, 2000.0), far)
    assert _check(_ellipsoid([450.0] * 3), _crop_camera(64, 2000.0), far,
                  max_outside_fraction=0.99) is not None  # the limit is the config key


def test_camera_inside_and_origin_off_keep_their_messages():
    with pytest.raises(InputError, match="the camera at 400 mm is inside or behind the object"):
        _check(_ellipsoid([450.0] * 3))  # 900 mm (4.5 box sides) around a camera 400 mm away
    with pytest.raises(InputError, match="origin is not on the object.*--recenter"):
        _check(_ellipsoid([40.0] * 3) + [0.0, 0.0, 90.0])


def test_full_frame_box_is_the_square_its_image_shows():
    cam = Camera(np.asarray(LINEMOD_K), 640, 480, 400.0, full_frame=True)
    assert cam.box_side_mm == pytest.approx(480 / 573.57043 * 400)  # 335 mm
    assert _check(_ellipsoid([140.0, 60.0, 70.0]), cam) is None  # 280 mm fits 640x480
    with pytest.raises(InputError, match="times the 335 mm square that the 640x480 image shows "
                                         "at 400 mm"):
        _check(_ellipsoid([140.0, 60.0, 70.0]) * 10, cam)


# ------------------------------------------------------------------ real renders
def _main(args, capsys):
    from blender_templates.cli import main

    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def _ellipsoid_ply(path, semi_mm=(140.0, 60.0, 70.0), scale=1.0):
    """A coloured 280 mm ellipsoid (642 vertices) written in mm * ``scale`` file units."""
    d = icosphere(3)
    colours = (np.abs(d) * 180 + 40).astype(int)
    return write_ply(path, d * np.asarray(semi_mm) * scale, icosphere_faces(3), colours)


def _nothing_left(out):
    return not any(p.exists() for p in (out, out.with_name(out.name + ".partial"),
                                        lock_path(out)))


@pytest.mark.render
@needs_bpy
def test_a_280mm_object_renders_clipped_like_the_crop_of_its_full_frame_render(tmp_path,
                                                                                capsys):
    cv2 = pytest.importorskip("cv2")
    mesh = _ellipsoid_ply(tmp_path / "obj_000001.ply")
    crop_out, full_out = tmp_path / "crop.h5", tmp_path / "full.h5"
    code, text = _main(["--models", mesh, *TINY, "--size", "64", "--out", crop_out], capsys)
    assert code == 0, text
    warnings = [line for line in text.splitlines() if "overflows" in line]
    assert warnings == [f"warning: obj 1 (obj_000001, {mesh}): overflows the 200 mm virtual "
                        f"box: 6 of 6 templates are clipped at the image border (by up to "
                        + warnings[0].split("(by up to ")[1]], text
    assert validate(crop_out).returncode == 0
    # the whole 280 mm object inside a 400x300 frame (f = 300 px: 200 mm = 150 px at 400 mm)
    code, text = _main(["--models", mesh, *TINY, "--full-frame", "--K", "300,300,199.5,149.5",
                        "--frame-size", "400x300", "--out", full_out], capsys)
    assert code == 0 and "overflows" not in text, text
    with load_bank(crop_out) as crop, load_bank(full_out) as full:
        record = crop.config["clipped"]["1"]
        assert record["templates"] == record["templates_clipped"] == 6
        assert 0.1 < record["worst_outside_fraction"] < 0.9 and record["max_overflow_px"] > 5
        assert full.config["clipped"] == {}
        masks, R, full_masks = crop.read("mask"), crop.read("R_m2c"), full.read("mask")
        K_full, R_full, t_full = full.read("K"), full.read("R_m2c"), full.read("t_m2c")
    for i, mask in enumerate(masks.astype(bool)):
        assert mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any()
        c = virtual_box_crop(K_full[i], R_full[i], t_full[i], 64, 200.0)
        np.testing.assert_allclose(c.R_m2c, R[i], atol=1e-6)  # the template's own pose
        warped = cv2.warpPerspective(full_masks[i].astype(np.float32), c.H, (64, 64),
                                     flags=cv2.INTER_LINEAR) >= 0.5
        assert iou(warped, mask) > 0.95, i


@pytest.mark.render
@needs_bpy
@pytest.mark.parametrize("scale, units, expected", [
    (1.0, "cm", "obj 1 (obj_000001, {mesh}): wrong units? the object is 2800 mm across, 14.0 "
                "times the 200 mm virtual box (limit 5)"),
    (0.001, "mm", "obj 1 (obj_000001, {mesh}): implausible units: diameter 0.28 mm with --units "
                  "mm"),  # metres read as mm: sources.py's plausible size (5 mm .. 3 m)
    (0.03, "mm", "obj 1 (obj_000001, {mesh}): wrong units? the object is 8.4 mm across, 0.042 "
                 "times the 200 mm virtual box (limit 0.05; 1.3 px in the 32x32 image)"),
])
def test_wrong_units_are_refused_with_the_units_message(tmp_path, capsys, scale, units,
                                                        expected):
    mesh = _ellipsoid_ply(tmp_path / "obj_000001.ply", scale=scale)
    out = tmp_path / "bank.h5"
    code, text = _main(["--models", mesh, "--units", units, *TINY, "--size", "32", "--out", out],
                       capsys)
    assert code == 2 and expected.format(mesh=mesh) in text, text
    assert "Traceback" not in text and _nothing_left(out)


def _sliver(path):
    """A 20 mm triangle 0.001 mm wide through the origin: passes every check, covers no pixel."""
    return write_ply(path, [[-10.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 0.001, 0.0]],
                     [[0, 1, 2]])


def _rows(partial):
    import h5py

    with h5py.File(partial, "r", locking=False) as h5:
        return int(h5["templates"].attrs["rows_committed"])


@pytest.mark.render
@needs_bpy
def test_a_refusal_after_committed_rows_keeps_the_partial_for_resume(tmp_path, capsys):
    models = tmp_path / "models"
    models.mkdir()
    write_box(models / "obj_000001.ply")
    _sliver(models / "obj_000002.ply")
    out = tmp_path / "bank.h5"
    partial = out.with_name(out.name + ".partial")
    args = ["--models", models, "--units", "mm", *TINY, "--size", "32", "--out", out]
    for resume in ([], ["--resume"]):  # object 1's rows were deleted with the partial before
        code, text = _main([*args, *resume], capsys)
        assert code == 2, text
        assert (f"obj 2 (obj_000002, {models / 'obj_000002.ply'}): empty template (view_id 0"
                in text and f"({partial} is kept with the 6 templates committed before this: "
                            f"fix the cause and rerun with --resume to continue)" in text), text
        assert partial.exists() and _rows(partial) == 6
        assert not out.exists() and not lock_path(out).exists()
    v, f = box_mesh((50.0, 30.0, 20.0))
    write_ply(models / "obj_000002.ply", v, f)  # the fix
    code, text = _main([*args, "--resume"], capsys)
    assert code == 0 and "12 templates (6 rendered now)" in text, text
    assert validate(out).returncode == 0 and not partial.exists()
    with load_bank(out) as bank:
        assert np.bincount(bank.read("obj_id")).tolist() == [0, 6, 6]


@pytest.mark.render
@needs_bpy
def test_a_refusal_before_any_row_leaves_nothing(tmp_path, capsys):
    mesh = _sliver(tmp_path / "obj_000001.ply")
    out = tmp_path / "bank.h5"
    code, text = _main(["--models", mesh, "--units", "mm", *TINY, "--size", "32", "--out", out],
                       capsys)
    assert code == 2 and "empty template (view_id 0" in text and "is kept" not in text, text
    assert _nothing_left(out)


@pytest.mark.render
@needs_bpy
def test_the_clipping_record_is_the_same_in_every_shard_and_on_resume(tmp_path, capsys):
    from template_bank.merge import merge_banks

    models = tmp_path / "models"
    models.mkdir()
    write_box(models / "obj_000001.ply")
    _ellipsoid_ply(models / "obj_000002.ply")  # 280 mm: clipped; its rows are all in shard 1
    args = ["--models", models, "--units", "mm", *TINY, "--size", "32", "--num-shards", "2"]
    shards = [tmp_path / f"s{i}.h5" for i in range(2)]
    for i, shard in enumerate(shards):
        code, text = _main([*args, "--shard-index", i, "--out", shard], capsys)
        assert code == 0 and text.count("overflows the 200 mm virtual box") == 1, text
    code, text = _main([*args, "--shard-index", 0, "--resume", "--out", shards[0]], capsys)
    assert code == 0 and "(0 rendered now)" in text, text  # the stored config compares equal
    configs = []
    for shard in shards:
        with load_bank(shard) as bank:
            configs.append(bank.config)
            assert bank.object_ids == [len(configs)]
    assert configs[0]["clipped"] == configs[1]["clipped"] and list(configs[0]["clipped"]) == ["2"]
    assert validate(merge_banks(tmp_path / "merged.h5", shards)).returncode == 0
