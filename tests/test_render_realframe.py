"""A template rendered at the ground-truth pose of a real LINEMOD photo matches its mask.

Frames 0, 32 and 500 of LINEMOD scene 6 (the cat; ../shared/data/bop_mini): the mesh rendered
full-frame with the frame's K and pose must cover the ground-truth mask (IoU >= 0.9), and so
must the 64 px template rendered through the virtual-box crop of that pose, compared with the
real mask warped by the crop homography H (nearest neighbour, numpy). (The IoU is about 0.94:
the ground-truth masks of bop_mini sit about 0.5 px up-left of our renders, i.e. they were
rendered with pixel centres at +0.5; our convention is checked analytically in
test_render_geometry.py.)
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from test_render_util import (
    LM_FRAMES,
    LM_MODELS,
    iou,
    needs_bpy,
    needs_shared,
    read_png_bpy,
    scene_gt,
)

from posekit.geometry.crops import virtual_box_crop

pytestmark = [pytest.mark.render, needs_bpy]
FRAMES = (0, 32, 500)


@pytest.fixture(scope="module")
def cat_renderer():
    needs_shared()
    from blender_templates.config import make_config
    from blender_templates.objects.sources import discover
    from blender_templates.scene.render import Renderer

    renderer = Renderer(make_config({"samples": 16, "denoise": "off"}), 640, 480)
    renderer.set_object(discover(str(LM_MODELS), [6])[0])
    yield renderer
    renderer.close()


@pytest.mark.parametrize("frame", FRAMES)
def test_full_frame_render_matches_the_real_mask(cat_renderer, frame):
    from blender_templates.scene.outputs import finalize

    K, R, t = scene_gt(frame)
    real = read_png_bpy(LM_FRAMES / "mask" / f"{frame:06d}_000000.png")[..., 0] > 0.5
    cat_renderer.set_intrinsics(K, 640, 480)
    raw = cat_renderer.render(R, t)
    mask = finalize(raw.rgba, raw.depth_m)["mask"]
    assert mask.shape == real.shape
    assert iou(mask, real) >= 0.9
    depth = finalize(raw.rgba, raw.depth_m)["depth_mm"]
    assert abs(np.median(depth[mask > 0]) - t[2]) < 80.0  # mm, within the cat's radius


@pytest.mark.parametrize("frame", FRAMES)
def test_crop_template_matches_the_warped_real_mask(cat_renderer, frame):
    from blender_templates.scene.outputs import finalize

    size = 64
    K, R, t = scene_gt(frame)
    real = read_png_bpy(LM_FRAMES / "mask" / f"{frame:06d}_000000.png")[..., 0] > 0.5
    crop = virtual_box_crop(K, R, t, size)
    warped = cv2.warpPerspective(real.astype(np.uint8), crop.H, (size, size),
                                 flags=cv2.INTER_NEAREST)  # 0 outside
    cat_renderer.set_intrinsics(crop.K_crop, size, size)
    raw = cat_renderer.render(crop.R_m2c, crop.t_m2c)
    mask = finalize(raw.rgba, raw.depth_m)["mask"]
    assert iou(mask, warped) >= 0.9
