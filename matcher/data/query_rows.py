"""One ground-truth instance of a BOP image -> one query row (crop + ground truth).

The crop follows the protocol of the dataset (``datasets/*.json`` ``crop``):

* ``virtual_box`` (LINEMOD, O-LM): :func:`posekit.geometry.crops.virtual_box_crop` from the GT
  pose, a square of ``box_side_mm`` at the object origin, aligned with the object's up axis;
  the row's pose and ``K`` are those of the virtual crop camera (``t_m2c = (0, 0, |t|)``).
* ``bbox`` (T-LESS): :func:`posekit.geometry.crops.bbox_crop` of the GT amodal mask's bounding box
  (``scene_gt_info`` ``bbox_obj``, else the mask's box); the row keeps the source pose and
  ``K = H @ K_source``.

Masks: ``mask`` is BOP's full (amodal) ``mask/``; where a dataset lacks it, the CAD model's
silhouette at the GT pose (``mask_source="model"``). ``mask_visib`` is BOP's ``mask_visib/``;
where a dataset has no such folder, the full mask (``visib_source="mask"``; right for LINEMOD,
whose objects are not occluded). ``visib_fract`` comes from ``scene_gt_info`` when present,
else it is measured on the source image. Depth (z-depth in the crop camera, mm) is the whole
crop of the sensor depth: on occluded object pixels it is the occluder's, which VSD's visibility
test needs (0 where the sensor has no value; BOP's VSD counts those pixels as visible).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from matcher.data.bop import BopScene, read_depth_mm, read_mask, read_rgb
from matcher.data.crop_warp import CropSampler, crop_depth_mm
from matcher.data.protocols import QueryRecord
from matcher.data.raster import render_silhouette
from posekit.bop.io import BopFormatError, Mesh
from posekit.geometry.crops import bbox_crop, mask_box, virtual_box_crop, warp_points
from posekit.geometry.pose_error import view_dir_from_pose
from template_bank.schema import CROP_PADDED, CROP_TRUNCATED

# BOP's masks (official ones and those of shared/bop_mini) are rendered with the principal point
# in the pixel-corner convention: a silhouette rendered with K shifted by this reproduces them
# exactly (IoU 1.000 on bop_mini lm/000006 and lmo/000002, 0.94 without the shift).
BOP_MASK_PRINCIPAL_SHIFT_PX = -0.5


@dataclass(frozen=True)
class CropSpec:
    """How to crop: ``method`` ``virtual_box`` or ``bbox``, square side ``size_px``."""

    method: str
    size_px: int
    box_side_mm: float = 200.0
    align_up: bool = True

    def __post_init__(self) -> None:
        if self.method not in ("virtual_box", "bbox"):
            raise ValueError(f"crop method {self.method!r} is not 'virtual_box' or 'bbox'")


@dataclass(frozen=True)
class FrameCheck:
    """Expected source image size ``(height, width)`` (the dataset definition's camera)."""

    height: int
    width: int


def _where(scene: BopScene, rec: QueryRecord) -> str:
    return f"{scene.dir}: scene {rec.scene_id} image {rec.im_id} instance {rec.inst_id} " \
           f"(obj {rec.obj_id})"


def check_frame(shape: tuple, K: np.ndarray, expected: FrameCheck | None, where: str) -> None:
    """Raise :class:`BopFormatError` when the image size disagrees with K or the definition."""
    h, w = shape[:2]
    if expected is not None and (h, w) != (expected.height, expected.width):
        raise BopFormatError(f"{where}: image is {w}x{h}, the dataset's camera is "
                             f"{expected.width}x{expected.height}")
    cx, cy = K[0, 2], K[1, 2]
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise BopFormatError(f"{where}: K {np.round(K, 3).tolist()} does not fit a {w}x{h} image "
                             f"(principal point outside, or non-positive focal length)")


def bop_silhouette(mesh: Mesh, K: np.ndarray, R_m2c: np.ndarray, t_m2c: np.ndarray,
                   image_hw: tuple[int, int]) -> np.ndarray:
    """Full mask (H, W) uint8 0/1 of ``mesh`` at a GT pose, aligned like BOP's masks."""
    K_bop = np.array(K, dtype=np.float64)
    K_bop[:2, 2] += BOP_MASK_PRINCIPAL_SHIFT_PX
    return render_silhouette(mesh.vertices_mm, mesh.faces, K_bop, R_m2c, t_m2c, image_hw)


def load_masks(scene: BopScene, rec: QueryRecord, hw: tuple[int, int], gt, K: np.ndarray,
               mesh: Mesh | None) -> tuple[np.ndarray, np.ndarray]:
    """(mask, mask_visib) of one instance in the source image, (H, W) uint8 0/1, visib in mask."""
    where = _where(scene, rec)
    path = scene.mask_path(rec.im_id, rec.inst_id)
    if path is not None:
        mask = read_mask(path)
    elif mesh is not None:
        mask = bop_silhouette(mesh, K, gt.R_m2c, gt.t_m2c, hw)
    else:
        raise BopFormatError(f"{where}: no full mask in {scene.dir / 'mask'} and no CAD model "
                             f"to render it")
    visib_path = scene.mask_path(rec.im_id, rec.inst_id, visible=True)
    if visib_path is not None:
        visib = read_mask(visib_path)
    elif not scene.has_folder("mask_visib"):
        visib = mask.copy()
    else:
        raise BopFormatError(f"{where}: {scene.dir / 'mask_visib'} has no "
                             f"{rec.im_id:06d}_{rec.inst_id:06d}.png")
    for name, m in (("mask", mask), ("mask_visib", visib)):
        if m.shape != hw:
            raise BopFormatError(f"{where}: {name} is {m.shape[1]}x{m.shape[0]}, the RGB image "
                                 f"{hw[1]}x{hw[0]}")
    if path is None:
        mask |= visib  # a rendered silhouette must contain the observed visible pixels
    return mask, visib & mask


def _bbox_of(mask: np.ndarray, info: dict | None, where: str) -> np.ndarray:
    if info and "bbox_obj" in info and info["bbox_obj"][2] > 0 and info["bbox_obj"][3] > 0:
        return np.asarray(info["bbox_obj"], np.float64)
    if not np.any(mask):
        raise BopFormatError(f"{where}: empty mask and no bbox_obj in scene_gt_info: cannot "
                             f"place a bounding-box crop")
    return mask_box(mask)


def _crop_geometry(spec: CropSpec, K, gt, mask, info, where):
    """(H, K_crop, R_m2c, t_m2c, R_c2v or None) of the crop."""
    if spec.method == "virtual_box":
        c = virtual_box_crop(K, gt.R_m2c, gt.t_m2c, spec.size_px, spec.box_side_mm,
                             spec.align_up)
        return c.H, c.K_crop, c.R_m2c, c.t_m2c, c.R_c2v
    c = bbox_crop(K, _bbox_of(mask, info, where), spec.size_px)
    return c.H, c.K_crop, gt.R_m2c.copy(), gt.t_m2c.copy(), None


def _truncated(H: np.ndarray, mask: np.ndarray, size: int) -> bool:
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return False
    uv = warp_points(H, np.stack([xs, ys], axis=1).astype(np.float64))
    return bool(((uv < -0.5) | (uv > size - 0.5)).any())


def _source_frame(scene: BopScene, rec: QueryRecord, expected: FrameCheck | None, where: str):
    """(gt, camera, rgb) of the instance's source image, its object and size checked."""
    gt = scene.instance(rec.im_id, rec.inst_id)
    if gt.obj_id != rec.obj_id:
        raise BopFormatError(f"{where}: scene_gt.json has object {gt.obj_id} at this instance")
    cam = scene.frame_camera(rec.im_id)
    rgb_path = scene.rgb_path(rec.im_id)
    if rgb_path is None:
        raise BopFormatError(f"{where}: no image {rec.im_id:06d}.png/.jpg in {scene.dir / 'rgb'}")
    rgb = read_rgb(rgb_path)
    check_frame(rgb.shape, cam.K, expected, f"{rgb_path}")
    return gt, cam, rgb


def _visib_fract(info: dict | None, mask: np.ndarray, visib: np.ndarray) -> float:
    """BOP's ``visib_fract`` where ``scene_gt_info`` has it, else measured on the masks."""
    if info and "visib_fract" in info:
        return float(info["visib_fract"])
    return float(visib.sum()) / max(int(mask.sum()), 1)


def _crop_flags(sampler: CropSampler, H: np.ndarray, mask: np.ndarray, size: int) -> np.uint8:
    flags = CROP_PADDED if sampler.padded else 0
    flags |= CROP_TRUNCATED if _truncated(H, mask, size) else 0
    return np.uint8(flags)


def _crop_depth(scene: BopScene, rec: QueryRecord, cam, hw: tuple, sampler: CropSampler,
                R_c2v, where: str) -> np.ndarray:
    """The crop of the source image's sensor depth (mm), in the crop camera."""
    depth_path = scene.depth_path(rec.im_id)
    if depth_path is None:
        raise BopFormatError(f"{where}: no depth image in {scene.dir / 'depth'}")
    depth = read_depth_mm(depth_path, cam.depth_scale_mm)
    if depth.shape != hw:
        raise BopFormatError(f"{depth_path}: depth is {depth.shape[1]}x{depth.shape[0]}, "
                             f"the RGB image {hw[1]}x{hw[0]}")
    # the whole crop of the sensor depth, as the camera saw the scene (occluders included):
    # VSD's visibility test needs the depth in front of the occluded object pixels
    return crop_depth_mm(depth, sampler, cam.K, R_c2v)


def make_query_row(scene: BopScene, rec: QueryRecord, spec: CropSpec, *,
                   expected: FrameCheck | None = None, with_depth: bool = False,
                   mesh: Mesh | None = None) -> dict[str, np.ndarray]:
    """Crop one instance and gather its ground truth as one row of a query bank.

    Parameters
    ----------
    scene : BopScene
        The instance's scene.
    rec : QueryRecord
        ``(scene_id, im_id, inst_id, obj_id)``.
    spec : CropSpec
        Crop method and size S.
    expected : FrameCheck, optional
        Source image size required by the dataset definition.
    with_depth : bool
        Also crop ``depth/`` (``depth_mm`` in the row).
    mesh : Mesh, optional
        CAD model (mm), used only where ``mask/`` is missing.

    Returns
    -------
    dict
        ``rgb`` (S, S, 3) uint8 RGB, ``mask`` / ``mask_visib`` (S, S) uint8 0/1, ``depth_mm``
        (S, S) float64 (only ``with_depth``), ``R_m2c`` (3, 3), ``t_m2c`` (3,) mm and ``K`` (3, 3)
        of the crop camera, ``view_dir`` (3,), ``obj_id``, ``scene_id``, ``im_id``,
        ``inst_id`` (int), ``visib_fract`` (float), ``crop_flags`` (uint8 bits).
    """
    where = _where(scene, rec)
    gt, cam, rgb = _source_frame(scene, rec, expected, where)
    hw = rgb.shape[:2]
    mask, visib = load_masks(scene, rec, hw, gt, cam.K, mesh)
    info = scene.instance_info(rec.im_id, rec.inst_id)
    visib_fract = _visib_fract(info, mask, visib)
    H, K_crop, R, t, R_c2v = _crop_geometry(spec, cam.K, gt, mask, info, where)
    sampler = CropSampler(H, spec.size_px, hw)
    row = {"rgb": sampler.bilinear(rgb), "mask": sampler.nearest(mask),
           "mask_visib": sampler.nearest(visib), "R_m2c": R, "t_m2c": t, "K": K_crop,
           "view_dir": view_dir_from_pose(R, t), "obj_id": rec.obj_id,
           "scene_id": rec.scene_id, "im_id": rec.im_id, "inst_id": rec.inst_id,
           "visib_fract": min(max(visib_fract, 0.0), 1.0)}
    row["crop_flags"] = _crop_flags(sampler, H, mask, spec.size_px)
    if with_depth:
        row["depth_mm"] = _crop_depth(scene, rec, cam, hw, sampler, R_c2v, where)
    return row
