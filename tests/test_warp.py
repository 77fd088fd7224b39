"""The project's two image samplers, both ``cv2.warpPerspective``: query / re-crop warps
(``matcher.data.crop_warp``: edge pixels replicated inside the image extent, 0 beyond) and
in-plane rotations of renders (``blender_templates.scene.inplane``: 0 outside the canvas).

The convention under test: integer pixel (u, v) has its centre at (u, v) px, pixel (0, 0)
covers [-0.5, 0.5]^2. Nearest sampling takes ``rint`` of the position (ties to even) and is
exact; bilinear sampling rounds the position to 1/32 px (OpenCV's ``INTER_BITS = 5``), so on
an image with gradient (gx, gy) per px a value is off by at most (|gx| + |gy|) / 64.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from blender_templates.scene import inplane
from matcher.data.crop_warp import CropSampler, crop_depth_mm
from posekit.geometry.crops import template_K, virtual_box_crop
from posekit.geometry.poses import inplane_image_rotation_2x3

BILINEAR_STEP_PX = 1 / 32  # OpenCV's sampling-position grid for INTER_LINEAR
K_LM = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]])
R_LM = np.array([[0.0950661, 0.983309, -0.155129], [0.741596, -0.173913, -0.647911],
                 [-0.664076, -0.0534488, -0.745752]])


def _ramp(hw, gx, gy, channels=()):
    """float64 image ``gx * u + gy * v + 7`` of shape hw + channels."""
    v, u = np.mgrid[0:hw[0], 0:hw[1]].astype(np.float64)
    return np.broadcast_to((gx * u + gy * v + 7.0)[(...,) + (None,) * len(channels)],
                           tuple(hw) + tuple(channels)).copy()


def _shift(du, dv):
    return np.array([[1.0, 0, du], [0, 1, dv], [0, 0, 1]])


# ---- matcher.data.crop_warp -------------------------------------------------------------------

def test_crop_identity_is_exact_and_not_padded():
    image = np.random.default_rng(0).integers(0, 256, (10, 12, 3), dtype=np.uint8)
    sampler = CropSampler(np.eye(3), 10, (10, 12))
    assert not sampler.padded
    np.testing.assert_array_equal(sampler.nearest(image), image[:, :10])
    np.testing.assert_array_equal(sampler.bilinear(image), image[:, :10])
    np.testing.assert_array_equal(sampler.bilinear(image.astype(float)), image[:, :10])
    bigger = CropSampler(np.eye(3), 14, (10, 12))
    out = bigger.nearest(image)
    assert bigger.padded and (out[10:] == 0).all() and (out[:, 12:] == 0).all()


@pytest.mark.parametrize("du, dv", [(1, 0), (0, 1), (-1, 0), (2, -1)])
def test_crop_shift_by_whole_pixels_moves_the_image(du, dv):
    image = np.arange(1, 65, dtype=np.uint8).reshape(8, 8)
    sampler = CropSampler(_shift(du, dv), 8, (8, 8))
    expected = np.zeros_like(image)  # crop pixel (u', v') shows source (u' - du, v' - dv)
    expected[max(dv, 0):8 + min(dv, 0), max(du, 0):8 + min(du, 0)] = \
        image[max(-dv, 0):8 - max(dv, 0), max(-du, 0):8 - max(du, 0)]
    assert sampler.padded
    np.testing.assert_array_equal(sampler.nearest(image), expected)
    np.testing.assert_array_equal(sampler.bilinear(image), expected)


def test_crop_pixel_centres_are_integer_coordinates():
    # H = diag(2, 2, 1) scales about (0, 0): with centres at integer coordinates crop pixel
    # (2i, 2j) is exactly source pixel (i, j), crop pixel 2i + 1 lies half-way between i and i+1
    # (with centres at half-integers the same upsampling would need a 0.5 px offset in H)
    image = np.random.default_rng(1).uniform(0, 1, (6, 6))
    sampler = CropSampler(np.diag([2.0, 2.0, 1.0]), 12, (6, 6))
    assert not sampler.padded  # crop pixel 11 maps to 5.5, on the source's outer edge
    lin = sampler.bilinear(image)
    np.testing.assert_array_equal(lin[::2, ::2], image)
    np.testing.assert_allclose(lin[1:-1:2, 1:-1:2],  # weights 0.5 = 16 / 32: on OpenCV's grid
                               (image[:-1, :-1] + image[1:, :-1] + image[:-1, 1:]
                                + image[1:, 1:]) / 4, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(lin[::2, -1], image[:, -1])  # the edge is replicated
    # nearest: rint, ties (i + 0.5) to the even pixel
    even = [min(i + i % 2, 5) for i in range(6)]  # 5.5 -> 6, which is the edge pixel 5
    np.testing.assert_array_equal(sampler.nearest(image)[1::2, 1::2], image[np.ix_(even, even)])
    np.testing.assert_array_equal(sampler.iu[0, 1::2], even)


def test_crop_half_pixel_shift_averages_neighbours():
    image = np.arange(1, 101, dtype=np.uint8).reshape(10, 10)
    half = CropSampler(_shift(-0.5, 0), 9, (10, 10))
    np.testing.assert_allclose(half.bilinear(image.astype(float))[:, :9],
                               (image[:9, :9] + image[:9, 1:10]) / 2.0)


def test_crop_bilinear_within_the_opencv_tolerance():
    crop = virtual_box_crop(K_LM, R_LM, np.array([71.6, -158.2, 1050.8]), 224)
    sampler = CropSampler(crop.H, 224, (480, 640))
    gx, gy = 3.0, -5.0  # per px
    out = sampler.bilinear(_ramp((480, 640), gx, gy, (3,)))
    u, v = sampler.uv[..., 0], sampler.uv[..., 1]
    inner = (u > 0) & (u < 639) & (v > 0) & (v < 479)  # off the replicated edge
    assert inner.mean() > 0.9
    err = np.abs(out[..., 0] - (gx * u + gy * v + 7.0))[inner]
    assert err.max() <= (abs(gx) + abs(gy)) * BILINEAR_STEP_PX / 2 + 1e-9
    assert err.max() > 0  # the rounding is there: the bound is not vacuous
    # uint8 noise: at most 1/32 of the 255-level range of a 2 x 2 cell, plus the rounding
    noise = np.random.default_rng(1).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    exact = _bilinear_reference(noise.astype(float), u, v)
    diff = np.abs(sampler.bilinear(noise) - exact)[inner]
    assert diff.max() <= 255 * BILINEAR_STEP_PX + 1 and diff.mean() < 1.0


def _bilinear_reference(image, u, v):
    """Exact float64 bilinear interpolation at (u, v), coordinates clamped to the image."""
    h, w = image.shape[:2]
    u, v = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
    u0 = np.minimum(np.floor(u).astype(int), w - 2)
    v0 = np.minimum(np.floor(v).astype(int), h - 2)
    a, b = (u - u0)[..., None], (v - v0)[..., None]
    return ((1 - a) * (1 - b) * image[v0, u0] + a * (1 - b) * image[v0, u0 + 1]
            + (1 - a) * b * image[v0 + 1, u0] + a * b * image[v0 + 1, u0 + 1])


def test_crop_nearest_is_rint_of_the_position_and_keeps_dtypes():
    crop = virtual_box_crop(K_LM, R_LM, np.array([400.0, -158.2, 700.0]), 224)
    sampler = CropSampler(crop.H, 224, (480, 640))
    assert sampler.padded
    depth = np.random.default_rng(2).uniform(1, 2000, (480, 640))
    out = sampler.nearest(depth)
    uv = sampler.uv
    iu = np.clip(np.rint(uv[..., 0]), 0, 639).astype(int)
    iv = np.clip(np.rint(uv[..., 1]), 0, 479).astype(int)
    np.testing.assert_array_equal(out[sampler.inside], depth[iv, iu][sampler.inside])
    np.testing.assert_array_equal(out[sampler.inside],  # iu / iv: the pixels OpenCV took
                                  depth[sampler.iv, sampler.iu][sampler.inside])
    assert (out[~sampler.inside] == 0).all()
    for dtype in (np.uint8, np.uint16, np.float32, bool):
        got = sampler.nearest(depth.astype(dtype))
        assert got.dtype == np.dtype(dtype)
        np.testing.assert_array_equal(got, np.where(sampler.inside, depth.astype(dtype)[iv, iu],
                                                    0).astype(dtype))
    with pytest.raises(TypeError, match="int64"):
        sampler.nearest(depth.astype(np.int64))
    with pytest.raises(ValueError, match="does not match"):
        sampler.nearest(depth[:10])


def test_crop_depth_matches_rotation_free_case():
    sampler = CropSampler(np.diag([0.5, 0.5, 1.0]), 4, (8, 8))
    depth = np.arange(64, dtype=float).reshape(8, 8)
    np.testing.assert_array_equal(crop_depth_mm(depth, sampler, np.eye(3)), depth[::2, ::2])


# ---- blender_templates.scene.inplane -------------------------------------------------------------

def _square(size, seed=3):
    rng = np.random.default_rng(seed)
    rgba = rng.uniform(0, 1, (size, size, 4)).astype(np.float32)
    depth = rng.uniform(0.3, 0.5, (size, size)).astype(np.float32)
    return rgba, depth


@pytest.mark.parametrize("theta, k", [(0.0, 0), (90.0, 1), (180.0, 2), (-90.0, 3), (270.0, 3)])
def test_inplane_quarter_turns_are_exact_rot90(theta, k):
    # counter-clockwise as displayed (y down) is np.rot90's sense (first axis towards second)
    size = 9
    K = template_K(size)  # principal point at the image centre (4, 4)
    rgba, depth = _square(size)
    canvas = inplane.Canvas(K, size, size, 0, 0)
    out_rgba, out_depth = inplane.rotate(rgba, depth, theta, canvas, K, size, size)
    np.testing.assert_array_equal(out_rgba, np.rot90(rgba, k))
    np.testing.assert_array_equal(out_depth, np.rot90(depth, k))


def test_inplane_zero_angle_is_the_crop_and_a_pixel_shift_moves_by_one_pixel():
    size = 16
    K = template_K(size)
    canvas = inplane.canvas_for(K, size, size)
    rgba, depth = _square(canvas.width)
    crop = inplane.crop_center(rgba, depth, canvas, size, size)
    same = inplane.rotate(rgba, depth, 0.0, canvas, K, size, size)
    for a, b in zip(crop, same, strict=True):
        np.testing.assert_array_equal(a, b)
    # the canvas' principal point one pixel right: output pixel u shows canvas pixel u + 1
    rgba, depth = _square(size)
    Kc = K.copy()
    Kc[0, 2] += 1
    shifted = inplane.Canvas(Kc, size, size, 1, 0)
    out_rgba, out_depth = inplane.rotate(rgba, depth, 0.0, shifted, K, size, size)
    np.testing.assert_array_equal(out_rgba[:, :-1], rgba[:, 1:])
    np.testing.assert_array_equal(out_depth[:, :-1], depth[:, 1:])
    assert (out_depth[:, -1] == 0).all()  # beyond the canvas: 0
    # half a pixel: the last column samples x = 15.5, half-way to the 0 beyond the canvas
    half = inplane.Canvas(K + [[0, 0, 0.5], [0, 0, 0], [0, 0, 0]], size, size, 0, 0)
    out, _ = inplane.rotate(rgba, depth, 0.0, half, K, size, size)
    np.testing.assert_allclose(out[:, -1], rgba[:, -1] / 2, rtol=1e-6)


def test_inplane_rotation_within_the_opencv_tolerance():
    size, theta = 40, 37.0
    K = template_K(size)
    canvas = inplane.canvas_for(K, size, size)
    gx, gy = 0.01, 0.02  # per px, a smooth linear RGBA ramp
    rgba = _ramp((canvas.height, canvas.width), gx, gy, (4,)).astype(np.float32)
    depth = np.arange(canvas.height * canvas.width, dtype=np.float32).reshape(rgba.shape[:2])
    out_rgba, out_depth = inplane.rotate(rgba, depth, theta, canvas, K, size, size)
    # canvas point of output pixel p: the inverse of the image rotation, moved by the padding
    A = np.vstack([inplane_image_rotation_2x3(theta, K[:2, 2]), [0, 0, 1]])
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    src = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(A).T
    x, y = src[..., 0] + canvas.pad_left, src[..., 1] + canvas.pad_top
    err = np.abs(out_rgba[..., 1] - (gx * x + gy * y + 7.0))
    assert err.max() <= (gx + gy) * BILINEAR_STEP_PX / 2 + 1e-5  # + float32 rounding
    np.testing.assert_array_equal(out_depth, depth[np.rint(y).astype(int), np.rint(x).astype(int)])
    assert math.isclose(float(out_rgba[..., 3].mean()), float(np.mean(gx * x + gy * y + 7.0)),
                        rel_tol=1e-4)
