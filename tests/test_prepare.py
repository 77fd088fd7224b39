"""``python -m matcher.prepare`` on the real frames of shared/bop_mini, crop geometry, bad input."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from bopgen import write_models_info, write_png, write_scene

import template_bank as tb
from matcher.data.bop import BopScene, read_depth_mm, read_mask
from matcher.data.cli import main
from matcher.data.crop_warp import CropSampler
from matcher.data.query_rows import bop_silhouette
from matcher.data.raster import render_silhouette
from posekit.bop.io import read_ply
from posekit.geometry.crops import virtual_box_crop
from template_bank.schema import CROP_PADDED, CROP_TRUNCATED

K_TLESS = [1075.65091572, 0.0, 360.0, 0.0, 1073.90347929, 270.0, 0.0, 0.0, 1.0]


def _iou(a, b) -> float:
    a, b = a.astype(bool), b.astype(bool)
    return (a & b).sum() / (a | b).sum()


def _centroid(mask) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


def _run(capsys, *args) -> tuple[int, str]:
    code = main([str(a) for a in args] + ["--quiet"])
    out = capsys.readouterr()
    return code, out.out + out.err


@pytest.fixture(scope="module")
def mini(request):
    from conftest import SHARED

    if not SHARED.is_dir():
        pytest.skip(f"{SHARED} not present (reference data of the project's team)")
    return SHARED / "data" / "bop_mini"


@pytest.fixture(scope="module")
def lm_banks(mini, tmp_path_factory):
    out = tmp_path_factory.mktemp("lm")
    paths = {}
    for size in (64, 224):
        paths[size] = out / f"lm_cat_{size}.h5"
        code = main(["--dataset", "lm", "--root", str(mini / "lm"), "--split", "split2",
                     "--test-set", "unseen", "--size", str(size), "--out", str(paths[size]),
                     "--quiet"])
        assert code == 0
    return paths


@pytest.fixture(scope="module")
def lmo_bank(mini, tmp_path_factory):
    path = tmp_path_factory.mktemp("lmo") / "lmo_can_cat_224.h5"
    code = main(["--dataset", "lmo", "--root", str(mini / "lmo"), "--models",
                 str(mini / "lm" / "models"), "--split", "split1", "--test-set", "all",
                 "--obj-ids", "5,6", "--size", "224", "--out", str(path), "--quiet"])
    assert code == 0
    return path


def test_help_documents_every_option(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    module = subprocess.run([sys.executable, "-m", "matcher.prepare", "--help"],
                            capture_output=True, text=True)
    assert module.returncode == 0 and "--test-set" in module.stdout
    for option in ("--dataset", "--protocol", "--root", "--split", "--test-set", "--size",
                   "--out", "--obj-ids", "--box-side-mm", "--models", "--targets", "--depth",
                   "https://bop.felk.cvut.cz/datasets/"):
        assert option in text


def test_real_query_sets_validate(lm_banks, lmo_bank):
    out = subprocess.run([sys.executable, "-m", "template_bank", "validate",
                          str(lm_banks[64]), str(lm_banks[224]), str(lmo_bank)],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("OK ") == 3


def test_lm_cat_rows(lm_banks):
    with tb.load_bank(lm_banks[224]) as bank:
        assert bank.kind == "queries" and bank.image_size == (224, 224)
        assert bank.object_ids == [6] and bank.object(6).name == "cat"
        assert bank.object(6).diameter_mm == pytest.approx(154.5455, abs=1e-3)
        assert bank.object(6).mesh_sha256 and "depth" not in bank.fields
        np.testing.assert_array_equal(bank.read("im_id"), [0, 32, 500])
        np.testing.assert_array_equal(bank.read("scene_id"), [6, 6, 6])
        np.testing.assert_array_equal(bank.read("mask_visib"), bank.read("mask"))
        np.testing.assert_array_equal(bank.read("visib_fract"), [1, 1, 1])
        assert bank.read("crop_flags").tolist() == [0, 0, 0]
        config = bank.config
    assert config["mask_sources"] == {"mask: BOP mask/": 3,
                                      "mask_visib: the full mask (dataset has no mask_visib/)": 3}
    assert config["crop"] == {"method": "virtual_box", "size_px": 224, "box_side_mm": 200.0,
                              "align_up": True}


@pytest.mark.parametrize("size", [64, 224])
def test_crop_geometry_on_real_frames(mini, lm_banks, size):
    scene = BopScene(mini / "lm" / "test", 6)
    mesh = read_ply(mini / "lm" / "models" / "obj_000006.ply")
    centre = (size - 1) / 2
    with tb.load_bank(lm_banks[size]) as bank:
        for row in range(len(bank)):
            im_id = int(bank.read("im_id", row))
            gt, K = scene.instance(im_id, 0), scene.frame_camera(im_id).K
            crop = virtual_box_crop(K, gt.R_m2c, gt.t_m2c, size, 200.0)
            cam = SimpleNamespace(**{k: np.asarray(bank.read(k, row), np.float64)
                                     for k in ("K", "R_m2c", "t_m2c")},
                                  image_hw=tuple(int(v) for v in bank.image_size))
            np.testing.assert_allclose(cam.K, crop.K_crop)
            np.testing.assert_allclose(cam.R_m2c, crop.R_m2c)
            # the object origin projects onto the crop centre
            uv = cam.K @ cam.t_m2c
            np.testing.assert_allclose(uv[:2] / uv[2], [centre, centre], atol=1e-9)
            # the 200 mm box at the origin spans the crop exactly
            d = cam.t_m2c[2]
            corners = np.array([[-100.0, -100.0, d], [100.0, 100.0, d]]) @ cam.K.T
            np.testing.assert_allclose(corners[:, :2] / corners[:, 2:], [[-0.5, -0.5],
                                       [size - 0.5, size - 0.5]], atol=1e-9)
            # warping is exact: the warped silhouette equals the one seen by the crop camera
            direct = render_silhouette(mesh.vertices_mm, mesh.faces, cam.K, cam.R_m2c,
                                       cam.t_m2c, cam.image_hw)
            source = render_silhouette(mesh.vertices_mm, mesh.faces, K, gt.R_m2c, gt.t_m2c,
                                       (480, 640))
            warped = CropSampler(crop.H, size, (480, 640)).nearest(source)
            assert _iou(warped, direct) > 0.95
            assert np.abs(_centroid(warped) - _centroid(direct)).max() < 0.5
            # the stored GT mask is centred where the pose says, up to BOP's half pixel
            stored = bank.read("mask", row)
            px = cam.K[0, 0] / K[0, 0]  # crop pixels per source pixel
            assert _iou(stored, direct) > 0.9
            assert np.abs(_centroid(stored) - _centroid(direct)).max() < 0.5 * px + 0.5


def test_lmo_rows_depth_and_masks(mini, lmo_bank):
    scene = BopScene(mini / "lmo" / "test", 2)
    with tb.load_bank(lmo_bank) as bank:
        assert bank.object_ids == [5, 6] and "depth" in bank.fields
        np.testing.assert_array_equal(bank.read("inst_id"), [1, 2])
        np.testing.assert_allclose(bank.read("visib_fract"),
                                   [scene.instance_info(3, i)["visib_fract"] for i in (1, 2)],
                                   rtol=1e-6)
        mask, visib = bank.read("mask"), bank.read("mask_visib")
        depth = bank.read("depth_mm").astype(np.float64)
        # the sensor's depth of the whole crop: also where the occluders / background are
        assert (visib <= mask).all() and ((depth > 0) & (visib == 0)).any()
        config = bank.config
        for row, inst_id in enumerate((1, 2)):
            gt, K = scene.instance(3, inst_id), scene.frame_camera(3).K
            crop = virtual_box_crop(K, gt.R_m2c, gt.t_m2c, 224)
            # depth is z in the crop camera: back in the source camera it is the PNG's depth
            v, u = np.nonzero(depth[row])
            X_crop = np.stack([u, v, np.ones_like(u)], 1) @ np.linalg.inv(crop.K_crop).T
            X_crop *= depth[row][v, u][:, None]
            X_src = X_crop @ crop.R_c2v
            uv = X_src @ K.T
            uv = uv[:, :2] / uv[:, 2:]
            sampler = CropSampler(crop.H, 224, (480, 640))
            source_depth = read_depth_mm(scene.depth_path(3), scene.frame_camera(3).depth_scale_mm)
            iu, iv = sampler.iu[v, u], sampler.iv[v, u]
            # each crop pixel took the depth of its nearest source pixel: back in the source
            # camera, the point lies within that pixel, at the PNG's depth
            assert np.abs(uv - np.stack([iu, iv], 1)).max() < 0.6
            np.testing.assert_allclose(X_src[:, 2], source_depth[iv, iu], atol=0.5)
            # exactly: z in the crop camera of the source pixel's point (stored in 0.1 mm steps)
            X_pixel = np.stack([iu, iv, np.ones_like(iu)], 1) @ np.linalg.inv(K).T
            z_crop = (X_pixel * source_depth[iv, iu][:, None]) @ crop.R_c2v[2]
            np.testing.assert_allclose(depth[row][v, u], z_crop, atol=0.051)
            assert abs(np.median(depth[row][v, u]) - crop.t_m2c[2]) < bank.object(
                gt.obj_id).diameter_mm / 2
    assert "mask: CAD model silhouette at the GT pose (mask/ missing)" in config["mask_sources"]


def _copy_lm(mini, dst, *, im_ids=(0,), K=None, t=None, keep_masks=True):
    """A one-scene LINEMOD folder built from lm/test/000006, optionally with a changed K / t."""
    src = mini / "lm" / "test" / "000006"
    gt = json.loads((src / "scene_gt.json").read_text())
    info = json.loads((src / "scene_gt_info.json").read_text())
    frames = {}
    for im_id in im_ids:
        entry = dict(gt[str(im_id)][0])
        if t is not None:
            entry["cam_t_m2c"] = list(t)
        frames[im_id] = [entry]
    scene = write_scene(dst / "test", 6, frames, K=K or json.loads(
        (src / "scene_camera.json").read_text())["0"]["cam_K"],
        gt_info={i: info[str(i)] for i in im_ids} if t is None else None)
    (scene / "rgb").mkdir()
    for im_id in im_ids:
        shutil.copy(src / "rgb" / f"{im_id:06d}.png", scene / "rgb")
        if keep_masks:
            (scene / "mask").mkdir(exist_ok=True)
            shutil.copy(src / "mask" / f"{im_id:06d}_000000.png", scene / "mask")
    shutil.copytree(mini / "lm" / "models", dst / "models")
    return dst


def _lm_args(root, out, *extra):
    return ["--dataset", "lm", "--root", root, "--split", "split2", "--test-set", "unseen",
            "--size", "64", "--out", out, *extra]


def test_crop_outside_the_image_is_padded_and_flagged(mini, tmp_path, capsys):
    # the cat moved to the top-left corner: the virtual box reaches outside the image; the full
    # mask is rendered from the model (mask/ removed) so that it matches the new pose
    root = _copy_lm(mini, tmp_path / "lm", t=(-560.0, -400.0, 1050.0), keep_masks=False)
    out = tmp_path / "q.h5"
    code, text = _run(capsys, *_lm_args(root, out))
    assert code == 0, text
    with tb.load_bank(out) as bank:
        flags = int(bank.read("crop_flags", 0))
        assert flags & CROP_PADDED and not flags & CROP_TRUNCATED
        rgb = bank.read("rgb", 0)
        assert (rgb[:8, :8] == 0).all() and rgb[40:, 40:].any()
    assert tb.validate_bank(out) == []


@pytest.mark.parametrize("case", ["no_root", "no_model_info", "principal_point", "image_size",
                                  "no_gt", "exists", "corrupt_mask", "no_instance"])
def test_bad_input_fails_cleanly(mini, tmp_path, capsys, case):
    out = tmp_path / "q.h5"
    root = tmp_path / "lm"
    args, expect = None, None
    if case == "no_root":
        args, expect = _lm_args(tmp_path / "nowhere", out), "folder not found"
    elif case == "no_model_info":
        args = ["--dataset", "lmo", "--root", mini / "lmo", "--models", mini / "lm" / "models",
                "--split", "split1", "--test-set", "unseen", "--out", out]
        expect = "models_info.json: object 1 is absent"
    elif case == "principal_point":
        _copy_lm(mini, root, K=[572.4, 0, 700.0, 0, 573.6, 242.0, 0, 0, 1])
        args, expect = _lm_args(root, out), "000000.png: K .* does not fit a 640x480 image"
    elif case == "image_size":
        _copy_lm(mini, root)
        write_png(root / "test" / "000006" / "rgb" / "000000.png", np.zeros((240, 320, 3),
                                                                           np.uint8))
        args, expect = _lm_args(root, out), "image is 320x240, the dataset's camera is 640x480"
    elif case == "no_gt":
        _copy_lm(mini, root)
        (root / "test" / "000006" / "scene_gt.json").unlink()
        args, expect = _lm_args(root, out), "scene 6 has no ground truth"
    elif case == "exists":
        out.write_text("keep me")
        args, expect = _lm_args(mini / "lm", out), "exists; pass --overwrite"
    elif case == "corrupt_mask":  # found only while writing: the partial file is removed
        _copy_lm(mini, root, im_ids=(0, 32))
        (root / "test" / "000006" / "mask" / "000032_000000.png").write_bytes(b"garbage")
        args, expect = _lm_args(root, out, "--batch", "1"), "000032_000000.png: unreadable"
    elif case == "no_instance":
        _copy_lm(mini, root)
        args, expect = _lm_args(root, out, "--obj-ids", "8"), "objects \\[8\\] have no instance"
    code, text = _run(capsys, *args)
    assert code == 2  # bad input (one exit-code convention for the matcher commands)
    assert text.startswith("matcher.prepare: error: ")
    assert re.search(expect, text), text
    assert not tb.writer.partial_path(out).exists()
    assert (out.read_text() == "keep me") if case == "exists" else not out.exists()


def _tless_folder(mini, root, centre_uv):
    """One synthetic T-LESS frame (720x540): object 19 rendered at a pose whose origin projects
    to ``centre_uv``, on a noise background; occluded on its right third."""
    mesh = read_ply(mini / "tless" / "models" / "obj_000019.ply")
    K = np.array(K_TLESS).reshape(3, 3)
    z = 700.0
    t = np.array([(centre_uv[0] - K[0, 2]) * z / K[0, 0], (centre_uv[1] - K[1, 2]) * z / K[1, 1],
                  z])
    R = np.diag([1.0, -1.0, -1.0])
    mask = bop_silhouette(mesh, K, R, t, (540, 720))
    visib = mask.copy()
    ys, xs = np.nonzero(mask)
    visib[:, xs.min() + 2 * (xs.max() - xs.min()) // 3:] = 0
    rgb = np.random.default_rng(0).integers(0, 255, (540, 720, 3), dtype=np.uint8)
    rgb[mask > 0] = 120
    bbox = [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1),
            int(ys.max() - ys.min() + 1)]
    info = {0: [{"bbox_obj": bbox, "px_count_all": int(mask.sum()),
                 "px_count_visib": int(visib.sum()), "visib_fract": visib.sum() / mask.sum()}]}
    scene = write_scene(root / "test_primesense", 1,
                        {0: [{"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist(),
                              "obj_id": 19}]}, K=K_TLESS, depth_scale=0.1, gt_info=info)
    write_png(scene / "rgb" / "000000.png", rgb)
    write_png(scene / "mask" / "000000_000000.png", mask * 255)
    write_png(scene / "mask_visib" / "000000_000000.png", visib * 255)
    depth = np.where(mask > 0, z / 0.1, 0).astype(np.uint16)
    write_png(scene / "depth" / "000000.png", depth)
    models_info = json.loads((mini / "tless" / "models" / "models_info.json").read_text())
    models_info["19"]["symmetries_discrete"] = [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0,
                                                 1]]
    write_models_info(root / "models_cad", {int(k): v for k, v in models_info.items()})
    shutil.copy(mini / "tless" / "models" / "obj_000019.ply", root / "models_cad")
    (root / "test_targets_bop19.json").write_text(json.dumps(
        [{"scene_id": 1, "im_id": 0, "obj_id": 19, "inst_count": 1}]))
    return root, bbox, K, R, t


def _tless_args(root, out):
    return ["--dataset", "tless", "--root", root, "--test-set", "unseen", "--size", "224",
            "--out", out]


def test_tless_bbox_crop_end_to_end(mini, tmp_path, capsys):
    root, bbox, K, R, t = _tless_folder(mini, tmp_path / "tless", (372.0, 280.0))
    out = tmp_path / "tless.h5"
    code, text = _run(capsys, *_tless_args(root, out))
    assert code == 0, text
    with tb.load_bank(out) as bank:
        row = bank.row(0)
        sym = bank.object(19).symmetry
        assert sym["symmetries_discrete"][0][:3] == [-1, 0, 0]
        np.testing.assert_allclose(row["R_m2c"], R)  # bbox crops keep the source pose
        np.testing.assert_allclose(row["t_m2c"], t)
        side = max(bbox[2], bbox[3])
        np.testing.assert_allclose(row["K"][0, 0], K[0, 0] * 224 / side)
        ys, xs = np.nonzero(row["mask"])
        long_axis = (xs.min(), xs.max()) if bbox[2] >= bbox[3] else (ys.min(), ys.max())
        assert long_axis[0] <= 1 and long_axis[1] >= 222  # the box's long side spans the crop
        assert row["visib_fract"] == pytest.approx(row["mask_visib"].sum() / row["mask"].sum(),
                                                   abs=0.02)
        depth = bank.read("depth_mm", 0)
        np.testing.assert_allclose(depth[row["mask_visib"] > 0], t[2], atol=0.1)
    assert tb.validate_bank(out) == []


def test_tless_bbox_crop_off_centre(mini, tmp_path, capsys):
    root = _tless_folder(mini, tmp_path / "tless", (150.0, 120.0))[0]
    code, text = _run(capsys, *_tless_args(root, tmp_path / "tless.h5"))
    assert code == 0, text


def test_truncated_occluded_crop_validates(mini, tmp_path, capsys):
    root = _copy_lm(mini, tmp_path / "lm")
    scene = root / "test" / "000006"
    mask = read_mask(scene / "mask" / "000000_000000.png")
    ys, xs = np.nonzero(mask)
    cy, cx = int(ys.mean()), int(xs.mean())
    visib = mask.copy()
    visib[cy - 12:cy + 12, cx - 12:cx + 12] = 0  # occluded where the small crop looks
    write_png(scene / "mask_visib" / "000000_000000.png", visib * 255)
    code, text = _run(capsys, *_lm_args(root, tmp_path / "q.h5", "--box-side-mm", "40"))
    assert code == 0, text
