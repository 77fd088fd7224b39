"""Full-frame query scenes (``--mode queries --full-frame``): a BOP folder that the project's own
BOP readers and ``matcher.prepare --dataset bop`` accept, whose prepared crops carry exactly the
poses of the crop scenes drawn from the same seed; masks, depth and ``scene_gt_info`` agree with
each other; resume renders only the missing frames; bad outputs are refused untouched."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image
from test_render_util import ROOT, needs_bpy, run_render

from matcher.data.bop import BopScene, read_depth_mm, read_mask
from posekit.bop.io import read_models_info, read_ply
from template_bank import Bank

pytestmark = [pytest.mark.render, needs_bpy]
# a small camera (LINEMOD's K scaled by 1/4): the frames render in about a second each
FRAME = ["--full-frame", "--K", "143,143.1,81.2,60.5", "--frame-size", "160,120"]
SCENE = ["--mode", "queries", "--models", "builtin:suzanne", "--samples", "4", "--quiet",
         "--test-set", "--backgrounds", "none", "--set-query", "distance_mm=[300,400]"]


def _prepare(root, out, crop="virtual") -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "matcher.prepare", "--dataset", "bop", "--root",
                           str(root), "--out", str(out), "--crop", crop, "--size", "64",
                           "--quiet"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=180)


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    out = tmp_path_factory.mktemp("frames") / "bop"
    proc = run_render([*SCENE, *FRAME, "--num-queries", "3", "--out", out])
    assert proc.returncode == 0, proc.stderr
    return out


def test_folder_reads_as_a_bop_dataset(frames):
    info = read_models_info(frames / "models" / "models_info.json")
    assert list(info) == [1] and info[1]["diameter"] > 0
    mesh = read_ply(frames / "models" / "obj_000001.ply")
    assert len(mesh.vertices_mm) > 100 and len(mesh.faces) > 100
    extent = mesh.vertices_mm.max(0) - mesh.vertices_mm.min(0)
    np.testing.assert_allclose(extent, [info[1][f"size_{a}"] for a in "xyz"], rtol=1e-5)
    scene = BopScene(frames / "test", 1)
    assert sorted(scene.gt) == [0, 1, 2]
    for im_id, (inst,) in scene.gt.items():
        K = scene.frame_camera(im_id).K
        np.testing.assert_allclose(K, [[143, 0, 81.2], [0, 143.1, 60.5], [0, 0, 1]])
        assert inst.obj_id == 1 and 300 <= np.linalg.norm(inst.t_m2c) <= 400
        assert Image.open(scene.rgb_path(im_id)).size == (160, 120)


def test_masks_depth_and_gt_info_agree(frames):
    scene = BopScene(frames / "test", 1)
    for im_id in scene.gt:
        mask = read_mask(scene.mask_path(im_id, 0)) > 0
        visib = read_mask(scene.mask_path(im_id, 0, visible=True)) > 0
        assert visib.any() and not (visib & ~mask).any()  # visible part of the full mask
        info = scene.gt_info[im_id][0]
        assert info["px_count_all"] == mask.sum() and info["px_count_visib"] == visib.sum()
        assert info["visib_fract"] == pytest.approx(visib.sum() / mask.sum())
        x, y, w, h = info["bbox_visib"]
        ys, xs = np.nonzero(visib)
        assert (x, y, x + w - 1, y + h - 1) == (xs.min(), ys.min(), xs.max(), ys.max())
        depth = read_depth_mm(scene.depth_path(im_id), scene.frame_camera(im_id).depth_scale_mm)
        assert (depth[visib] > 0).all()
        # the object's surface lies within a radius of its origin's depth (suzanne: ~1 m
        # builtin scaled to the diameter; the margin is the diameter itself)
        t_z = scene.gt[im_id][0].t_m2c[2]
        diameter = read_models_info(frames / "models" / "models_info.json")[1]["diameter"]
        assert np.abs(depth[visib] - t_z).max() < diameter


def test_prepared_crops_carry_the_poses_of_the_crop_scenes_of_the_same_seed(frames, tmp_path):
    proc = _prepare(frames, tmp_path / "q.h5")
    assert proc.returncode == 0, proc.stderr
    crops = tmp_path / "crops.h5"
    proc = run_render([*SCENE, "--size", "64", "--num-queries", "3", "--set-query",
                       "inplane_max_deg=0", "--set-query", "jitter_shift=0", "--set-query",
                       "jitter_scale=0", "--out", crops])
    assert proc.returncode == 0, proc.stderr
    with Bank(tmp_path / "q.h5") as a, Bank(crops) as b:
        assert len(a) == len(b) == 3
        np.testing.assert_allclose(a.read("R_m2c"), b.read("R_m2c"), atol=1e-6)
        np.testing.assert_allclose(a.read("t_m2c"), b.read("t_m2c"), atol=1e-3)
        # the same scene: the visible target overlaps (the crop scene's crop is the frame's
        # virtual box up to its resampling)
        for ma, mb in zip(a.read("mask"), b.read("mask"), strict=True):
            inter = (ma & mb).sum()
            assert inter / (ma | mb).sum() > 0.8
    proc = _prepare(frames, tmp_path / "box.h5", crop="bbox")
    assert proc.returncode == 0, proc.stderr


def test_resume_renders_only_missing_frames(frames, tmp_path):
    import shutil

    copy = tmp_path / "bop"
    shutil.copytree(frames, copy)
    gt_path = copy / "test" / "000001" / "scene_gt.json"
    gt = json.loads(gt_path.read_text())
    before = (copy / "test" / "000001" / "rgb" / "000000.png").read_bytes()
    del gt["2"]
    gt_path.write_text(json.dumps(gt))
    proc = run_render([*SCENE, *FRAME, "--num-queries", "3", "--resume", "--out", copy])
    assert proc.returncode == 0, proc.stderr
    assert "1 rendered now" in proc.stdout
    assert sorted(json.loads(gt_path.read_text())) == ["0", "1", "2"]
    assert (copy / "test" / "000001" / "rgb" / "000000.png").read_bytes() == before
    again = (copy / "test" / "000001" / "rgb" / "000002.png").read_bytes()
    assert again == (frames / "test" / "000001" / "rgb" / "000002.png").read_bytes()


@pytest.mark.parametrize("case", ["file", "foreign", "exists", "shards", "size"])
def test_bad_outputs_are_refused_untouched(tmp_path, frames, case):
    out = tmp_path / "out"
    extra: list[str] = []
    if case == "file":
        out.write_text("x")
    elif case == "foreign":
        out.mkdir()
        (out / "notes.txt").write_text("mine")
        extra = ["--overwrite"]
    elif case == "exists":
        import shutil

        shutil.copytree(frames, out)
    elif case == "shards":
        extra = ["--num-shards", "2", "--shard-index", "0"]
    else:
        extra = ["--size", "64"]
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    proc = run_render([*SCENE, *FRAME, "--num-queries", "1", "--out", out, *extra])
    assert proc.returncode == 2, proc.stderr
    assert "error" in proc.stderr and "Traceback" not in proc.stderr
    expected = {"file": "is a file", "foreign": "notes.txt", "exists": "--overwrite",
                "shards": "--num-shards 1", "size": "--size"}[case]
    assert expected in proc.stderr
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
