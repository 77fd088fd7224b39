"""Crop geometry: template intrinsics, object-centred virtual-camera crops, bounding-box crops.

The same functions define the template cameras and crop real images, so they are exact: a crop
is a homography ``H`` (3, 3) from original-image pixels (u, v, 1) to crop pixels plus the
intrinsics ``K_crop`` and pose of the camera that would have seen the crop directly. Image
warping itself is left to the caller (e.g. ``cv2.warpPerspective(img, H, (size, size))``, which
uses the same pixel-centre convention).

Conventions (the project's contract)
------------------------------------
* Pixel centres: integer pixel (u, v) has its centre at (u, v) (OpenCV / BOP). An image of width
  W spans [-0.5, W - 0.5]; its centre is ((W - 1) / 2, (H - 1) / 2).
* Poses are object-to-camera, OpenCV camera frame (x right, y down, z forward), mm.
* Bounding boxes are ``(x, y, w, h)`` in the BOP sense: the box covers the pixels x .. x + w - 1
  and y .. y + h - 1, so it spans [x - 0.5, x + w - 0.5] x [y - 0.5, y + h - 0.5] and its
  centre is (x + (w - 1) / 2, y + (h - 1) / 2). Values may be fractional.
* Virtual box crop (LINEMOD protocol): a virtual camera at the real camera's centre looks at the
  object origin (z axis along t / |t|); with ``align_up`` its up direction is the object's +z
  axis projected perpendicular to the ray (this removes the in-plane rotation); a square of side
  ``box_side_mm`` centred on the origin and perpendicular to the ray spans the whole crop.
  When the object's z axis is parallel to the ray, the virtual x axis is the object's -x axis
  projected perpendicular to the ray, the same rule as :func:`posekit.geometry.poses.look_at` at
  the poles, so every look-at template crops onto itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_PARALLEL_EPS = 1e-8


@dataclass(frozen=True)
class VirtualCrop:
    """Result of :func:`virtual_box_crop`.

    Attributes
    ----------
    K_crop : np.ndarray
        (3, 3) float64 intrinsics of the crop camera (px).
    R_c2v : np.ndarray
        (3, 3) float64 rotation from the original camera frame to the virtual crop camera frame.
    H : np.ndarray
        (3, 3) float64 homography, original pixels (u, v, 1) -> crop pixels.
    R_m2c : np.ndarray
        (3, 3) float64 object-to-crop-camera rotation, ``R_c2v @ R``.
    t_m2c : np.ndarray
        (3,) float64 object-to-crop-camera translation in mm, ``(0, 0, |t|)``.
    size_px : int
        Side of the square crop in pixels.
    """

    K_crop: np.ndarray
    R_c2v: np.ndarray
    H: np.ndarray
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    size_px: int


@dataclass(frozen=True)
class BoxCrop:
    """Result of :func:`bbox_crop`.

    Attributes
    ----------
    K_crop : np.ndarray
        (3, 3) float64 intrinsics of the crop, ``H @ K``.
    H : np.ndarray
        (3, 3) float64 affine (scale + shift) homography, original pixels -> crop pixels.
    square_xywh : np.ndarray
        (4,) float64 square region in original pixels, same convention as the input bbox.
    size_px : int
        Side of the square crop in pixels.
    """

    K_crop: np.ndarray
    H: np.ndarray
    square_xywh: np.ndarray
    size_px: int


def _check_size(size_px: int) -> int:
    if isinstance(size_px, bool) or not isinstance(size_px, int | np.integer) or size_px < 1:
        raise ValueError(f"size_px must be an int >= 1, got {size_px!r}")
    return int(size_px)


def template_K(size_px: int, distance_mm: float = 400.0, box_side_mm: float = 200.0) -> np.ndarray:
    """Intrinsics of a square crop in which a box of side ``box_side_mm`` at ``distance_mm`` spans
    exactly ``size_px`` pixels, with the optical axis through the crop centre.

    Parameters
    ----------
    size_px : int
        Crop side in pixels.
    distance_mm : float
        Depth of the box (the object origin) in mm.
    box_side_mm : float
        Side of the box in mm.

    Returns
    -------
    np.ndarray
        (3, 3) float64 ``[[f, 0, c], [0, f, c], [0, 0, 1]]`` with
        ``f = size_px * distance_mm / box_side_mm`` and ``c = (size_px - 1) / 2``
        (e.g. 224 px, 400 mm, 200 mm: f = 448, c = 111.5).
    """
    size = _check_size(size_px)
    if not (distance_mm > 0 and box_side_mm > 0):
        raise ValueError(f"distance_mm and box_side_mm must be > 0, got {distance_mm!r}, "
                         f"{box_side_mm!r}")
    f = size * float(distance_mm) / float(box_side_mm)
    c = (size - 1) / 2.0
    return np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])


def _perpendicular(v: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """Component of v perpendicular to the unit vector ``ray`` (not normalised)."""
    return v - (v @ ray) * ray


def _virtual_rotation(R_m2c: np.ndarray, ray: np.ndarray, align_up: bool) -> np.ndarray:
    """Rows = virtual camera axes in the original camera frame; z = ray."""
    up = R_m2c[:, 2] if align_up else np.array([0.0, -1.0, 0.0])
    up_perp = _perpendicular(up, ray)
    norm = np.linalg.norm(up_perp)
    if norm >= _PARALLEL_EPS:
        y = -up_perp / norm  # image y points down, opposite to "up"
        x = np.cross(y, ray)
    else:
        # Object -x (align_up) or camera +x as x axis: matches look_at's pole rule.
        side = -R_m2c[:, 0] if align_up else np.array([1.0, 0.0, 0.0])
        side_perp = _perpendicular(side, ray)
        x = side_perp / np.linalg.norm(side_perp)
        y = np.cross(ray, x)
    return np.stack([x, y, ray])


def ray_rotation(t_m2c: np.ndarray) -> np.ndarray:
    """``R_c2v`` (3, 3) float64: from the camera frame to a virtual camera at the same centre
    whose optical axis passes through the point ``t_m2c`` (3,) mm, with the camera's up (-y)
    direction kept (orthogonalised against the ray), the rotation of ``virtual_box_crop(...,
    align_up=False)``. A box crop (scale + shift, no rotation) of an object off the optical axis
    shows about what this virtual camera sees with the object on its axis, so a rotation read
    from an on-axis template is ``R_c2v @ R_m2c``, and ``R_m2c = R_c2v.T @ R_template``."""
    t = np.asarray(t_m2c, dtype=np.float64).reshape(3)
    norm = float(np.linalg.norm(t))
    if not norm > 0:
        raise ValueError(f"t_m2c must be a non-zero point, got {t.tolist()}")
    return _virtual_rotation(np.eye(3), t / norm, align_up=False)


def virtual_box_crop(K: np.ndarray, R_m2c: np.ndarray, t_m2c: np.ndarray, size_px: int,
                     box_side_mm: float = 200.0, align_up: bool = True) -> VirtualCrop:
    """Object-centred square crop through a virtual camera looking at the object origin.

    Parameters
    ----------
    K : np.ndarray
        (3, 3) intrinsics of the original image (px).
    R_m2c : np.ndarray
        (3, 3) object-to-camera rotation of the original image.
    t_m2c : np.ndarray
        (3,) object-to-camera translation in mm, t_z > 0.
    size_px : int
        Crop side in pixels.
    box_side_mm : float
        Side of the virtual square (centred on the object origin) mapped onto the crop, mm.
    align_up : bool
        True: the object's +z axis points up in the crop (in-plane rotation removed).
        False: keep the original camera's up (-y) direction, orthogonalised against the ray.

    Returns
    -------
    VirtualCrop
        ``K_crop = template_K(size_px, |t|, box_side_mm)``, ``H = K_crop @ R_c2v @ inv(K)``,
        crop pose ``(R_c2v @ R_m2c, (0, 0, |t|))``.
    """
    size = _check_size(size_px)
    K = np.asarray(K, dtype=np.float64)
    R = np.asarray(R_m2c, dtype=np.float64)
    t = np.asarray(t_m2c, dtype=np.float64).reshape(3)
    dist = float(np.linalg.norm(t))
    R_c2v = _virtual_rotation(R, t / dist, align_up)
    K_crop = template_K(size, dist, box_side_mm)
    H = K_crop @ R_c2v @ np.linalg.inv(K)
    return VirtualCrop(K_crop=K_crop, R_c2v=R_c2v, H=H, R_m2c=R_c2v @ R,
                       t_m2c=np.array([0.0, 0.0, dist]), size_px=size)


def mask_box(mask: np.ndarray) -> np.ndarray:
    """The box ``(x, y, w, h)`` float64 of the non-zero pixels of a mask, BOP convention (module
    docstring): ``(x, y)`` the top-left pixel, ``w, h`` pixel counts. The project's one mask ->
    box; a box in pixel-edge coordinates is ``(x - 0.5, y - 0.5, w, h)``. ValueError when the
    mask is empty."""
    ys, xs = np.nonzero(np.asarray(mask))
    if not len(xs):
        raise ValueError("empty mask: no bounding box")
    return np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1],
                    np.float64)


def bbox_crop(K: np.ndarray, bbox_xywh: np.ndarray, size_px: int, scale: float = 1.0) -> BoxCrop:
    """Square crop around a bounding box, resized to ``size_px`` (T-LESS protocol).

    The square has side ``max(w, h) * scale`` and the bbox's centre; its extent
    [x0 - 0.5, x0 + s - 0.5] maps onto the crop's [-0.5, size_px - 0.5].

    Parameters
    ----------
    K : np.ndarray
        (3, 3) intrinsics of the original image (px).
    bbox_xywh : array_like
        (4,) box (x, y, w, h) in pixels, BOP convention (see module docstring), w, h > 0.
    size_px : int
        Crop side in pixels.
    scale : float
        Enlargement factor of the square side.

    Returns
    -------
    BoxCrop
        ``H = [[k, 0, -k * (x0 - 0.5) - 0.5], [0, k, -k * (y0 - 0.5) - 0.5], [0, 0, 1]]`` with
        ``k = size_px / s`` and ``K_crop = H @ K``.
    """
    size = _check_size(size_px)
    x, y, w, h = (float(c) for c in np.asarray(bbox_xywh, dtype=np.float64).reshape(4))
    side = max(w, h) * float(scale)
    if not side > 0:
        raise ValueError(f"bbox side must be > 0, got bbox {bbox_xywh!r} and scale {scale!r}")
    # Continuous extent of the square: centre (x - 0.5 + w / 2, ...) +- side / 2.
    left = x - 0.5 + w / 2.0 - side / 2.0
    top = y - 0.5 + h / 2.0 - side / 2.0
    k = size / side
    H = np.array([[k, 0.0, -k * left - 0.5], [0.0, k, -k * top - 0.5], [0.0, 0.0, 1.0]])
    square = np.array([left + 0.5, top + 0.5, side, side])
    return BoxCrop(K_crop=H @ np.asarray(K, dtype=np.float64), H=H, square_xywh=square,
                   size_px=size)


def warp_points(H: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Apply a homography to pixel coordinates.

    Parameters
    ----------
    H : np.ndarray
        (3, 3) homography.
    uv : np.ndarray
        (N, 2) or (2,) pixel coordinates (u, v).

    Returns
    -------
    np.ndarray
        Same shape as ``uv``, float64 mapped coordinates.
    """
    uv = np.asarray(uv, dtype=np.float64)
    uv1 = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
    out = uv1 @ np.asarray(H, dtype=np.float64).T
    return out[..., :2] / out[..., 2:3]
