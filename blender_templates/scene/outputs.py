"""From a raw render (linear RGBA + z-depth in metres) to the bank's arrays.

* ``rgb``: uint8 (H, W, 3) sRGB, RGB order, composited on black: the premultiplied linear RGB
  encoded with the sRGB transfer function (IEC 61966-2-1), which is what Blender's "Standard"
  view transform does, then rounded.
* ``mask``: uint8 (H, W) 0/1, ``alpha >= mask_alpha`` (coverage; 0.5 puts the silhouette where
  the geometry's projected outline is, to sub-pixel precision on average).
* ``depth_mm``: float32 (H, W) z-depth along the optical axis in mm inside the mask, 0 outside.
  Blender's depth pass is not anti-aliased (it comes from single samples), so a few mask pixels
  on the silhouette may have no depth; they take the nearest depth of their 3x3 neighbourhood.
"""

from __future__ import annotations

import cv2
import numpy as np

NO_HIT_M = 1e5  # depth-pass values at or above this (Blender writes 1e10) mean "no object"


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """sRGB transfer function of linear values in [0, 1] (clipped); float32 in [0, 1]."""
    x = np.clip(np.asarray(linear, dtype=np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def srgb_uint8(linear_rgb: np.ndarray) -> np.ndarray:
    """(..., 3) linear RGB -> uint8 sRGB (rounded)."""
    return np.rint(linear_to_srgb(linear_rgb) * 255.0).astype(np.uint8)


def _fill_missing(depth: np.ndarray, need: np.ndarray, iterations: int = 3) -> np.ndarray:
    """Give pixels in ``need`` without depth (0) the smallest non-zero 3x3 neighbour depth."""
    depth = depth.copy()
    for _ in range(iterations):
        holes = need & (depth <= 0)
        if not holes.any():
            break
        # cv2.erode with a 3x3 box is the exact 3x3 minimum; the replicated border adds only
        # copies of pixels already in the window (its default border, FLT_MAX, would be finite)
        best = cv2.erode(np.where(depth > 0, depth, np.inf), np.ones((3, 3), np.uint8),
                         borderType=cv2.BORDER_REPLICATE)
        fill = holes & np.isfinite(best)
        depth[fill] = best[fill]
    return depth


def finalize(rgba: np.ndarray, depth_m: np.ndarray, mask_alpha: float = 0.5,
             scene_to_mm: float = 1000.0) -> dict[str, np.ndarray]:
    """Bank arrays of one template: ``{"rgb", "mask", "depth_mm"}`` (see module docstring).

    Parameters
    ----------
    rgba : (H, W, 4) float32 linear premultiplied RGB + alpha.
    depth_m : (H, W) float32 z-depth in scene units (m); >= NO_HIT_M or 0 where no object.
    mask_alpha : alpha threshold of the mask.
    scene_to_mm : mm per scene unit.
    """
    alpha = rgba[..., 3]
    mask = alpha >= mask_alpha
    hit = (depth_m > 0) & (depth_m < NO_HIT_M)
    depth = np.where(hit & mask, depth_m * scene_to_mm, 0.0).astype(np.float32)
    depth = _fill_missing(depth, mask)
    missing = mask & (depth <= 0)
    mask = mask & ~missing  # an isolated pixel with no depth anywhere near is not the object
    return {"rgb": srgb_uint8(rgba[..., :3]), "mask": mask.astype(np.uint8),
            "depth_mm": np.where(mask, depth, 0.0).astype(np.float32)}
