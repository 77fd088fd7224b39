"""BOP readers on the real frames of shared/bop_mini, and on broken synthetic folders."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from bopgen import gt_entry, write_png, write_scene
from PIL import Image

from matcher.data.bop import (
    BopScene,
    find_models_dir,
    list_scene_ids,
    nearest_rotation,
    read_depth_mm,
    read_mask,
    read_rgb,
    read_scene_gt,
    read_test_targets,
)
from matcher.data.query_rows import bop_silhouette
from matcher.data.raster import render_silhouette
from posekit.bop.io import BopFormatError, PlyError, read_models_info, read_ply
from posekit.datasets import load_dataset_def


@pytest.fixture
def bop_mini(shared_dir):
    return shared_dir / "data" / "bop_mini"


def _iou(a, b) -> float:
    a, b = a.astype(bool), b.astype(bool)
    return (a & b).sum() / (a | b).sum()


def test_lm_scene_files(bop_mini):
    scene = BopScene(bop_mini / "lm" / "test", 6)
    assert sorted(scene.gt) == [0, 32, 500]
    assert [g.obj_id for g in scene.gt[32]] == [6]
    lm_K = np.array(load_dataset_def("lm")["camera"]["K"])
    for im_id in scene.gt:
        cam = scene.frame_camera(im_id)
        np.testing.assert_allclose(cam.K, lm_K)
        assert cam.depth_scale_mm == 1.0
        R = scene.instance(im_id, 0).R_m2c
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert scene.depth_path(0) is None and not scene.has_folder("mask_visib")
    rgb = read_rgb(scene.rgb_path(0))
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8


def test_lm_mask_pixel_counts_agree_with_gt_info(bop_mini):
    scene = BopScene(bop_mini / "lm" / "test", 6)
    for im_id in scene.gt:
        mask = read_mask(scene.mask_path(im_id, 0))
        assert set(np.unique(mask)) <= {0, 1}
        assert mask.sum() == scene.instance_info(im_id, 0)["px_count_all"]


def test_lmo_mask_visib_counts_and_gt_info(bop_mini):
    scene = BopScene(bop_mini / "lmo" / "test", 2)
    assert [g.obj_id for g in scene.gt[3]] == [1, 5, 6, 8, 9, 10, 11, 12]
    for inst_id in (1, 2):  # can (5) and cat (6)
        info = scene.instance_info(3, inst_id)
        visib = read_mask(scene.mask_path(3, inst_id, visible=True))
        assert visib.sum() == info["px_count_visib"]
        assert info["visib_fract"] == pytest.approx(info["px_count_visib"] / info["px_count_all"])
    assert scene.mask_path(3, 0, visible=True) is None  # only 5 and 6 have masks here


def test_lmo_depth_scale_gives_millimetres(bop_mini, tmp_path):
    scene = BopScene(bop_mini / "lmo" / "test", 2)
    cam = scene.frame_camera(3)
    raw = np.asarray(Image.open(scene.depth_path(3)))
    depth = read_depth_mm(scene.depth_path(3), cam.depth_scale_mm)
    np.testing.assert_array_equal(depth, raw.astype(np.float64) * cam.depth_scale_mm)
    diameters = read_models_info(bop_mini / "lm" / "models" / "models_info.json")
    for inst_id in (1, 2):
        visib = read_mask(scene.mask_path(3, inst_id, visible=True)).astype(bool)
        measured = depth[visib & (depth > 0)]
        t_z = scene.instance(3, inst_id).t_m2c[2]
        obj_id = scene.instance(3, inst_id).obj_id
        assert abs(np.median(measured) - t_z) < diameters[obj_id]["diameter"] / 2
    # another depth_scale (e.g. YCB-V's 0.1) is applied to the same PNG values
    path = write_png(tmp_path / "d.png", np.array([[0, 10000]], np.uint16))
    np.testing.assert_array_equal(read_depth_mm(path, 0.1), [[0.0, 1000.0]])


def test_models_info_and_ply(bop_mini):
    models = find_models_dir(bop_mini / "lm")
    assert models == bop_mini / "lm" / "models"
    info = read_models_info(models / "models_info.json")
    assert sorted(info) == [5, 6] and info[6]["diameter"] == pytest.approx(154.5455, abs=1e-3)
    mesh = read_ply(models / "obj_000006.ply")
    assert mesh.vertices_mm.shape == (15736, 3) and mesh.faces.shape == (31468, 3)
    extent = mesh.vertices_mm.max(axis=0) - mesh.vertices_mm.min(axis=0)
    np.testing.assert_allclose(extent, [info[6]["size_x"], info[6]["size_y"], info[6]["size_z"]],
                               atol=1e-3)


def test_bop_masks_follow_the_pixel_corner_convention(bop_mini):
    """The silhouette with K's principal point moved by -0.5 px reproduces BOP's masks exactly;
    with the integer-centre K it is half a pixel off (documented in matcher.data.query_rows)."""
    scene = BopScene(bop_mini / "lm" / "test", 6)
    mesh = read_ply(bop_mini / "lm" / "models" / "obj_000006.ply")
    gt, K = scene.instance(500, 0), scene.frame_camera(500).K
    mask = read_mask(scene.mask_path(500, 0))
    assert _iou(bop_silhouette(mesh, K, gt.R_m2c, gt.t_m2c, mask.shape), mask) > 0.999
    plain = render_silhouette(mesh.vertices_mm, mesh.faces, K, gt.R_m2c, gt.t_m2c, mask.shape)
    assert 0.9 < _iou(plain, mask) < 0.97
    lmo = BopScene(bop_mini / "lmo" / "test", 2)
    can = read_ply(bop_mini / "lm" / "models" / "obj_000005.ply")
    gt = lmo.instance(3, 1)
    full = bop_silhouette(can, lmo.frame_camera(3).K, gt.R_m2c, gt.t_m2c, mask.shape)
    assert abs(int(full.sum()) - lmo.instance_info(3, 1)["px_count_all"]) <= 5
    visib = read_mask(lmo.mask_path(3, 1, visible=True))
    assert (visib & (1 - full)).sum() <= 2


def test_nearest_rotation_repairs_stored_digits(bop_mini):
    gt = read_scene_gt(bop_mini / "lmo" / "test" / "000002" / "scene_gt.json")
    for inst in gt[3]:
        np.testing.assert_allclose(inst.R_m2c @ inst.R_m2c.T, np.eye(3), atol=1e-12)
    R = np.eye(3) + 1e-4
    np.testing.assert_allclose(nearest_rotation(R), np.eye(3), atol=2e-4)


def test_missing_and_broken_files_are_named(tmp_path):
    with pytest.raises(BopFormatError, match="split folder not found"):
        list_scene_ids(tmp_path / "nope")
    with pytest.raises(BopFormatError, match="scene 3 not found"):
        BopScene(tmp_path, 3)
    (tmp_path / "000004").mkdir()
    with pytest.raises(BopFormatError, match="scene 4 has no ground truth"):
        _ = BopScene(tmp_path, 4).gt
    scene_dir = write_scene(tmp_path / "test", 1, {0: [gt_entry(1)]})
    (scene_dir / "scene_gt.json").write_text("{not json")
    with pytest.raises(BopFormatError, match=r"scene_gt.json: not valid JSON"):
        _ = BopScene(tmp_path / "test", 1).gt
    (scene_dir / "scene_gt.json").write_text(json.dumps({"0": [{"obj_id": 1}]}))
    with pytest.raises(BopFormatError, match="image 0 instance 0: bad entry"):
        _ = BopScene(tmp_path / "test", 1).gt
    bad_R = gt_entry(1, R=np.diag([1.0, 1.0, -1.0]))
    (scene_dir / "scene_gt.json").write_text(json.dumps({"0": [bad_R]}))
    with pytest.raises(BopFormatError, match="cam_R_m2c is not a rotation"):
        _ = BopScene(tmp_path / "test", 1).gt
    with pytest.raises(BopFormatError, match="no camera for image 7"):
        BopScene(tmp_path / "test", 1).frame_camera(7)
    (tmp_path / "models_info.json").write_text(json.dumps({"1": {"min_x": 0}}))
    with pytest.raises(BopFormatError, match="object 1 has no positive 'diameter'"):
        read_models_info(tmp_path / "models_info.json")
    (tmp_path / "targets.json").write_text(json.dumps([{"scene_id": 1}]))
    with pytest.raises(BopFormatError, match="targets.json: expected a list"):
        read_test_targets(tmp_path / "targets.json")
    with pytest.raises(BopFormatError, match="image not found"):
        read_rgb(tmp_path / "none.png")
    (tmp_path / "x.ply").write_text("hello")
    with pytest.raises(PlyError, match="not a PLY file"):
        read_ply(tmp_path / "x.ply")


def test_binary_ply_equals_ascii(bop_mini, tmp_path):
    src = bop_mini / "tless" / "models" / "obj_000019.ply"
    mesh = read_ply(src)
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(mesh.vertices_mm)}\nproperty float x\nproperty float y\n"
              f"property float z\nelement face {len(mesh.faces)}\n"
              "property list uchar int vertex_indices\nend_header\n").encode()
    faces = np.zeros(len(mesh.faces), [("n", "u1"), ("i", "<i4", (3,))])
    faces["n"], faces["i"] = 3, mesh.faces
    out = tmp_path / "bin.ply"
    out.write_bytes(header + mesh.vertices_mm.astype("<f4").tobytes() + faces.tobytes())
    binary = read_ply(out)
    np.testing.assert_allclose(binary.vertices_mm, mesh.vertices_mm, atol=1e-4)
    np.testing.assert_array_equal(binary.faces, mesh.faces)
    shutil.copy(src, tmp_path / "copy.ply")
    assert read_ply(tmp_path / "copy.ply").faces.shape == mesh.faces.shape
