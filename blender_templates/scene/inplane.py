"""In-plane rotations of a rendered template, with OpenCV (``cv2.warpPerspective``).

A template at in-plane angle theta (the image rotated counter-clockwise as displayed by theta
about the principal point; pose ``R' = Rz(-theta) @ R``, see ``posekit.geometry.poses``) is the
base (theta = 0) render rotated about the principal point. The three lights are fixed in the
frame of the base view's camera, so lighting turns with the image, as in the reference, which
rotated its renders; ``--inplane render`` reproduces this by rolling the light rig with the
camera (``Renderer.render(..., light_roll_deg=theta)``), and a test checks that both agree. (With
lights glued to the rolled camera instead, the light would always come from the same image
direction and no image rotation could reproduce the render.) To keep the corners of the rotated
image, the base is rendered on a larger *canvas* (same focal length, principal point moved by
the padding) that contains the output frame rotated by any angle (:func:`canvas_for`).

Pixel centres: integer pixel (u, v) has its centre at (u, v) px, pixel (0, 0) covers
[-0.5, 0.5] x [-0.5, 0.5] (OpenCV / BOP, ``posekit.geometry.poses``); the rotation is about the
principal point ``K[:2, 2]`` in these coordinates. Each output pixel centre is mapped back into
the canvas (inverse mapping) and the canvas is sampled there:

* linear premultiplied RGBA: bilinear (colours and coverage are filtered before the sRGB
  encoding and the alpha threshold). OpenCV rounds the sampling position to 1/32 px
  (``INTER_BITS = 5``), so a value differs from exact bilinear interpolation by at most 1/32 of
  the value range of its 2 x 2 neighbourhood;
* z-depth: nearest pixel, ``rint`` of the position (ties to even; depth is not interpolated
  across silhouettes), exact;
* outside the canvas everything is 0 (no object), also the out-of-canvas neighbours of a
  bilinear sample (``BORDER_CONSTANT``).

``warpPerspective`` rather than ``warpAffine``: for nearest sampling ``warpAffine`` first
rounds the position to 1/1024 px and then rounds half up, ``warpPerspective`` rounds the
double-precision position itself (checked with OpenCV 4.6 and 4.10).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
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


def _output_to_canvas(theta_deg: float, canvas: Canvas, K_out: np.ndarray) -> np.ndarray:
    """(3, 3) map of output pixel coordinates to the canvas coordinates they show (px -> px).

    Output pixel p' shows canvas point ``M^T (p' - c_out) + c_canvas`` where ``M`` is the
    rotation part of ``poses.inplane_image_rotation_2x3`` (source -> rotated image).
    """
    a = math.radians(theta_deg)
    c, s = math.cos(a), math.sin(a)
    # M = [[c, s], [-s, c]]  ->  M^T = [[c, -s], [s, c]]
    Mt = np.array([[c, -s], [s, c]])
    out = np.eye(3)
    out[:2, :2] = Mt
    out[:2, 2] = canvas.K[:2, 2] - Mt @ K_out[:2, 2]
    return out


def _warp(image: np.ndarray, out_to_canvas: np.ndarray, width: int, height: int,
          interpolation: int) -> np.ndarray:
    """``image`` sampled at ``out_to_canvas`` of each output pixel centre; 0 outside."""
    return cv2.warpPerspective(np.ascontiguousarray(image), out_to_canvas, (width, height),
                               flags=interpolation | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)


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
    M = _output_to_canvas(theta_deg, canvas, np.asarray(K_out, np.float64))
    rgba_out = _warp(np.asarray(rgba, np.float32), M, width, height, cv2.INTER_LINEAR)
    return rgba_out, _warp(depth, M, width, height, cv2.INTER_NEAREST)


def crop_center(rgba: np.ndarray, depth: np.ndarray, canvas: Canvas, width: int,
                height: int) -> tuple[np.ndarray, np.ndarray]:
    """The output frame at angle 0: an exact crop of the canvas (no resampling)."""
    t, left = canvas.pad_top, canvas.pad_left
    return rgba[t:t + height, left:left + width], depth[t:t + height, left:left + width]
