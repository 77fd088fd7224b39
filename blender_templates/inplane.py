"""In-plane rotations of a rendered template, exact, in numpy.

A template at in-plane angle theta (the image rotated counter-clockwise as displayed by theta
about the principal point; pose ``R' = Rz(-theta) @ R``, see ``template_bank.poses``) is the
base (theta = 0) render rotated about the principal point. The three lights are fixed in the
frame of the base view's camera, so lighting turns with the image, as in the reference, which
rotated its renders; ``--inplane render`` reproduces this by rolling the light rig with the
camera (``Renderer.render(..., light_roll_deg=theta)``), and a test checks that both agree. (With
lights glued to the rolled camera instead, the light would always come from the same image
direction and no image rotation could reproduce the render.) To keep the corners of the rotated
image, the base is rendered on a larger *canvas* (same focal length, principal point moved by
the padding) that contains the output frame rotated by any angle (:func:`canvas_for`).

Resampling: bilinear for the linear premultiplied RGBA (so that colours and coverage are
filtered before the sRGB encoding and the alpha threshold), nearest for z-depth (depth is not
interpolated across silhouettes); outside the canvas everything is 0 (no object).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Canvas:
    """A padded render that covers every in-plane rotation of a ``width`` x ``height`` output.

    ``K`` (3, 3) px is the canvas camera (the output K shifted by ``pad_left``, ``pad_top``);
    ``width``, ``height`` its size.
    """

    K: np.ndarray
    width: int
    height: int
    pad_left: int
    pad_top: int


def canvas_for(K: np.ndarray, width: int, height: int) -> Canvas:
    """Smallest integer-padded canvas that contains the output frame rotated about (cx, cy)."""
    K = np.asarray(K, dtype=np.float64)
    cx, cy = K[0, 2], K[1, 2]
    corners = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [-0.5, height - 0.5],
                        [width - 0.5, height - 0.5]])
    r = float(np.linalg.norm(corners - [cx, cy], axis=1).max()) + 1.0  # +1: bilinear footprint
    left = max(0, math.ceil(r - (cx + 0.5)))
    top = max(0, math.ceil(r - (cy + 0.5)))
    right = max(0, math.ceil(cx + r - (width - 0.5)))
    bottom = max(0, math.ceil(cy + r - (height - 0.5)))
    Kc = K.copy()
    Kc[0, 2] += left
    Kc[1, 2] += top
    return Canvas(Kc, width + left + right, height + top + bottom, left, top)


def _source_coords(theta_deg: float, canvas: Canvas, K_out: np.ndarray, width: int,
                   height: int) -> tuple[np.ndarray, np.ndarray]:
    """Canvas coordinates (x, y) sampled by each output pixel, each (height, width) float64.

    Output pixel p' shows canvas point ``M^T (p' - c_out) + c_canvas`` where ``M`` is the
    rotation part of ``poses.inplane_image_rotation_2x3`` (source -> rotated image).
    """
    a = math.radians(theta_deg)
    c, s = math.cos(a), math.sin(a)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    du, dv = u - K_out[0, 2], v - K_out[1, 2]
    # M = [[c, s], [-s, c]]  ->  M^T = [[c, -s], [s, c]]
    x = c * du - s * dv + canvas.K[0, 2]
    y = s * du + c * dv + canvas.K[1, 2]
    return x, y


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample (H, W, C) ``image`` at float coords; zero outside. Returns (h, w, C) float32."""
    h, w = image.shape[:2]
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    out = np.zeros(x.shape + image.shape[2:], np.float32)
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            xi, yi = x0 + dx, y0 + dy
            ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            vals = np.zeros_like(out)
            vals[ok] = image[yi[ok], xi[ok]]
            out += (wx * wy * vals).astype(np.float32)
    return out


def _nearest(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample (H, W) ``image`` at the nearest pixel; zero outside."""
    h, w = image.shape[:2]
    xi, yi = np.rint(x).astype(np.int64), np.rint(y).astype(np.int64)
    ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out = np.zeros(x.shape, image.dtype)
    out[ok] = image[yi[ok], xi[ok]]
    return out


def rotate(rgba: np.ndarray, depth: np.ndarray, theta_deg: float, canvas: Canvas,
           K_out: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """The output frame at in-plane angle ``theta_deg`` cut from a canvas render.

    Parameters
    ----------
    rgba : (canvas.height, canvas.width, 4) float32 linear premultiplied RGBA.
    depth : (canvas.height, canvas.width) float32 z-depth (any unit; 0 or huge = no object).
    theta_deg : in-plane angle, counter-clockwise as displayed.
    canvas : the canvas the base was rendered on (:func:`canvas_for`).
    K_out, width, height : output intrinsics (3, 3) px and size.

    Returns
    -------
    rgba_out : (height, width, 4) float32; depth_out : (height, width), dtype of ``depth``.
    """
    x, y = _source_coords(theta_deg, canvas, np.asarray(K_out, np.float64), width, height)
    return _bilinear(rgba, x, y), _nearest(depth, x, y)


def crop_center(rgba: np.ndarray, depth: np.ndarray, canvas: Canvas, width: int,
                height: int) -> tuple[np.ndarray, np.ndarray]:
    """The output frame at angle 0: an exact crop of the canvas (no resampling)."""
    t, left = canvas.pad_top, canvas.pad_left
    return rgba[t:t + height, left:left + width], depth[t:t + height, left:left + width]
