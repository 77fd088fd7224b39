"""Image warping for crops defined by a homography (``posekit.geometry.crops``), with OpenCV.

A crop is a homography ``H`` (3, 3) from source pixels (u, v, 1) to crop pixels. Pixel
centres: integer pixel (u, v) has its centre at (u, v) px in both images, pixel (0, 0) covers
[-0.5, 0.5] x [-0.5, 0.5] (OpenCV / BOP, ``posekit.geometry.poses``). Every crop pixel centre is
mapped back through ``inv(H)`` (inverse mapping) and the source is sampled there by
``cv2.warpPerspective``:

* colour: bilinear, between the pixel centres of the source; a sample inside the source's
  extent [-0.5, W - 0.5] x [-0.5, H - 0.5] but beyond its outermost pixel centres takes the
  edge pixel (``BORDER_REPLICATE``), so the image border is not darkened. OpenCV rounds the
  sampling position to 1/32 px (``INTER_BITS = 5``): a value differs from exact bilinear
  interpolation by at most 1/32 of the value range of its 2 x 2 neighbourhood (uint8: plus the
  rounding to an integer level);
* masks and depth: nearest pixel, ``rint`` of the double-precision position (ties, a position
  exactly half-way between two pixel centres, go to the even pixel), identical for all of them,
  so that masks and depth stay aligned; :attr:`CropSampler.iu` / ``iv`` are the source pixels
  it chose (read back from OpenCV, so they agree with it by construction);
* outside the source extent (or behind the source camera): 0, and the crop counts as
  *padded* (``template_bank.schema.CROP_PADDED``).

Depth of a virtual-camera crop: BOP depth is z-depth in the source camera; the crop camera is
rotated by ``R_c2v``, so :func:`crop_depth_mm` re-expresses each sampled point's depth along
the crop camera's optical axis (the point is unprojected at its source pixel and rotated).
"""

from __future__ import annotations

import cv2
import numpy as np

_W_EPS = 1e-9
# dtypes cv2.warpPerspective samples (bool is viewed as uint8); others are refused.
_CV_DTYPES = (np.uint8, np.uint16, np.int16, np.float32, np.float64)


class CropSampler:
    """Samples a square crop of a source image (see the module docstring for the rules).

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
        (S, S, 2) float64 source coordinates (u, v) px of crop pixel (row, col) = (v', u').
    inside : np.ndarray
        (S, S) bool, the source coordinate lies in the source extent (and in front).
    padded : bool
        Some crop pixel falls outside the source image.
    iu, iv : np.ndarray
        (S, S) int64 source column / row that :meth:`nearest` takes, clamped to the image.
    """

    def __init__(self, H: np.ndarray, size_px: int, source_hw: tuple[int, int]):
        self.size = int(size_px)
        self.height, self.width = (int(v) for v in source_hw)
        # crop -> source, computed once: OpenCV gets the same matrix (WARP_INVERSE_MAP)
        self.H_inv = np.linalg.inv(np.asarray(H, dtype=np.float64))
        v, u = np.mgrid[0:self.size, 0:self.size].astype(np.float64)
        p = np.stack([u, v, np.ones_like(u)], axis=-1) @ self.H_inv.T
        front = p[..., 2] > _W_EPS
        w = np.where(front, p[..., 2], 1.0)
        self.uv = np.where(front[..., None], p[..., :2] / w[..., None], -1e9)
        us, vs = self.uv[..., 0], self.uv[..., 1]
        self.inside = (front & (us >= -0.5) & (us <= self.width - 0.5)
                       & (vs >= -0.5) & (vs <= self.height - 0.5))
        self.padded = not bool(self.inside.all())
        # pixel indices as float32 images (exact below 2**24) sampled like any image
        cols = np.broadcast_to(np.arange(self.width, dtype=np.float32), (self.height, self.width))
        rows = np.broadcast_to(np.arange(self.height, dtype=np.float32)[:, None],
                               (self.height, self.width))
        self.iu = self._warp(cols, cv2.INTER_NEAREST).astype(np.int64)
        self.iv = self._warp(rows, cv2.INTER_NEAREST).astype(np.int64)

    def _check(self, image: np.ndarray) -> np.ndarray:
        image = np.asarray(image)
        if image.shape[:2] != (self.height, self.width):
            raise ValueError(f"image of shape {image.shape} does not match the sampler's source "
                             f"size {self.height}x{self.width}")
        return image

    def _warp(self, image: np.ndarray, interpolation: int) -> np.ndarray:
        """``image`` sampled at :attr:`uv` (edge pixels beyond the border), same shape."""
        out = cv2.warpPerspective(np.ascontiguousarray(image), self.H_inv, (self.size,) * 2,
                                  flags=interpolation | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_REPLICATE)
        return out.reshape((self.size, self.size) + image.shape[2:])  # cv2 drops a 1-channel axis

    def nearest(self, image: np.ndarray) -> np.ndarray:
        """Nearest-pixel crop of (H, W) or (H, W, C) ``image``; same dtype, 0 outside."""
        image = self._check(image)
        if image.dtype == np.bool_:
            return self.nearest(image.view(np.uint8)).view(np.bool_)
        if image.dtype not in _CV_DTYPES:
            raise TypeError(f"cannot crop an image of dtype {image.dtype} (OpenCV samples "
                            f"{', '.join(np.dtype(t).name for t in _CV_DTYPES)} and bool)")
        out = self._warp(image, cv2.INTER_NEAREST)
        out[~self.inside] = 0
        return out

    def bilinear(self, image: np.ndarray) -> np.ndarray:
        """Bilinear crop of (H, W) or (H, W, C) ``image``; uint8 stays uint8 (rounded), any
        other input is sampled as float64; 0 outside."""
        image = self._check(image)
        if image.dtype != np.uint8:
            image = image.astype(np.float64)
        out = self._warp(image, cv2.INTER_LINEAR)
        out[~self.inside] = 0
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
