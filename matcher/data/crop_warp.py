"""Image warping for crops defined by a homography (``template_bank.crops``), in numpy.

A crop is a homography ``H`` (3, 3) from source pixels (u, v, 1) to crop pixels, both with
integer pixel centres (OpenCV / BOP). Every crop pixel centre is mapped back through
``inv(H)`` (inverse mapping) and the source is sampled there:

* colour: bilinear, between the pixel centres of the source; a sample inside the source's
  extent [-0.5, W - 0.5] x [-0.5, H - 0.5] but beyond its outermost pixel centres takes the
  edge pixel, so the image border is not darkened;
* masks and depth: nearest pixel (``floor(x + 0.5)``), identical for all of them, so that
  masks and depth stay aligned;
* outside the source extent (or behind the source camera): 0, and the crop counts as
  *padded* (``template_bank.schema.CROP_PADDED``).

Depth of a virtual-camera crop: BOP depth is z-depth in the source camera; the crop camera is
rotated by ``R_c2v``, so :func:`crop_depth_mm` re-expresses each sampled point's depth along
the crop camera's optical axis (the point is unprojected at its source pixel and rotated).
"""

from __future__ import annotations

import numpy as np

_W_EPS = 1e-9


class CropSampler:
    """Source coordinates of every pixel centre of a square crop.

    Parameters
    ----------
    H : np.ndarray
        (3, 3) homography, source pixels -> crop pixels.
    size_px : int
        Crop side S (the crop is S x S).
    source_hw : tuple of int
        (height, width) of the source image.

    Attributes
    ----------
    uv : np.ndarray
        (S, S, 2) float64 source coordinates (u, v) of crop pixel (row, col) = (v', u').
    inside : np.ndarray
        (S, S) bool, the source coordinate lies in the source extent (and in front).
    padded : bool
        Some crop pixel falls outside the source image.
    """

    def __init__(self, H: np.ndarray, size_px: int, source_hw: tuple[int, int]):
        self.size = int(size_px)
        self.height, self.width = (int(v) for v in source_hw)
        v, u = np.mgrid[0:self.size, 0:self.size].astype(np.float64)
        p = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(np.asarray(H, float)).T
        front = p[..., 2] > _W_EPS
        w = np.where(front, p[..., 2], 1.0)
        self.uv = np.where(front[..., None], p[..., :2] / w[..., None], -1e9)
        us, vs = self.uv[..., 0], self.uv[..., 1]
        self.inside = (front & (us >= -0.5) & (us <= self.width - 0.5)
                       & (vs >= -0.5) & (vs <= self.height - 0.5))
        self.padded = not bool(self.inside.all())
        self.iu = np.clip(np.floor(us + 0.5), 0, self.width - 1).astype(np.int64)
        self.iv = np.clip(np.floor(vs + 0.5), 0, self.height - 1).astype(np.int64)

    def _check(self, image: np.ndarray) -> np.ndarray:
        image = np.asarray(image)
        if image.shape[:2] != (self.height, self.width):
            raise ValueError(f"image of shape {image.shape} does not match the sampler's source "
                             f"size {self.height}x{self.width}")
        return image

    def nearest(self, image: np.ndarray) -> np.ndarray:
        """Nearest-pixel crop of (H, W) or (H, W, C) ``image``; same dtype, 0 outside."""
        image = self._check(image)
        out = image[self.iv, self.iu]
        out[~self.inside] = 0
        return out

    def bilinear(self, image: np.ndarray) -> np.ndarray:
        """Bilinear crop of (H, W) or (H, W, C) ``image``; uint8 input is rounded back to
        uint8, float input stays float64; 0 outside."""
        image = self._check(image)
        u = np.clip(self.uv[..., 0], 0, self.width - 1)
        v = np.clip(self.uv[..., 1], 0, self.height - 1)
        u0 = np.minimum(np.floor(u).astype(np.int64), self.width - 2).clip(0)
        v0 = np.minimum(np.floor(v).astype(np.int64), self.height - 2).clip(0)
        u1, v1 = np.minimum(u0 + 1, self.width - 1), np.minimum(v0 + 1, self.height - 1)
        a, b = u - u0, v - v0
        if image.ndim == 3:
            a, b = a[..., None], b[..., None]
        src = image.astype(np.float64)
        out = ((1 - a) * (1 - b) * src[v0, u0] + a * (1 - b) * src[v0, u1]
               + (1 - a) * b * src[v1, u0] + a * b * src[v1, u1])
        out[~self.inside] = 0
        if image.dtype == np.uint8:
            return np.clip(np.rint(out), 0, 255).astype(np.uint8)
        return out


def crop_depth_mm(depth_mm: np.ndarray, sampler: CropSampler, K: np.ndarray,
                  R_c2v: np.ndarray | None = None) -> np.ndarray:
    """Crop a z-depth image and express it in the crop camera.

    Parameters
    ----------
    depth_mm : np.ndarray
        (H, W) float z-depth of the source image in mm, 0 = no measurement.
    sampler : CropSampler
        The crop's sampler (nearest pixel is used).
    K : np.ndarray
        (3, 3) intrinsics of the source image.
    R_c2v : np.ndarray, optional
        (3, 3) rotation from the source camera to the crop camera (virtual-box crops);
        ``None`` for crops that keep the source camera's axes (bounding-box crops).

    Returns
    -------
    np.ndarray
        (S, S) float64 z-depth along the crop camera's optical axis, mm; 0 where the source
        has no depth or outside the source image.
    """
    depth = sampler.nearest(np.asarray(depth_mm, dtype=np.float64))
    if R_c2v is None:
        return depth
    uv1 = np.stack([sampler.iu, sampler.iv, np.ones_like(sampler.iu)], axis=-1).astype(float)
    rays = uv1 @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T  # z = 1 in the source camera
    z_ratio = rays @ np.asarray(R_c2v, dtype=np.float64)[2]
    return np.where(depth > 0, depth * z_ratio, 0.0)
