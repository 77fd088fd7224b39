"""Readers for datasets in the BOP format (https://bop.felk.cvut.cz/datasets/).

A BOP dataset folder (e.g. ``lm/``, ``lmo/``, ``tless/``) holds ``models*/models_info.json`` and
``obj_XXXXXX.ply`` models (mm), and split folders (``test/``, ``test_primesense/``, ...) of scenes
``XXXXXX/`` with ``scene_gt.json`` (object-to-camera poses, mm), ``scene_camera.json`` (``cam_K``
and ``depth_scale``), optional ``scene_gt_info.json`` (boxes, pixel counts, ``visib_fract``),
``rgb/``, ``depth/``, ``mask/`` (full, amodal) and ``mask_visib/`` images named
``{im_id:06d}.png`` and ``{im_id:06d}_{inst_id:06d}.png``. The BOP'19 test lists are
``test_targets_bop19.json`` in the dataset folder.

Everything here is plain JSON / numpy / Pillow. Every error is a :class:`BopFormatError` whose
message names the file (and the scene, image, instance or object).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from matcher.data import images
from posekit.bop.io import BopFormatError, int_keys, read_json

MODELS_DIRS = ("models", "models_cad", "models_eval")  # searched in this order
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif")
# GT rotations are stored with about 8 digits and are not exactly orthonormal (LM-O's deviate by
# up to ~1e-4); up to this deviation they are projected onto the nearest rotation.
ROTATION_TOL = 1e-2


@dataclass(frozen=True)
class GTInstance:
    """One ground-truth object instance of an image (``scene_gt.json`` entry).

    Attributes
    ----------
    obj_id : int
        Object id.
    R_m2c : np.ndarray
        (3, 3) float64 object-to-camera rotation (OpenCV camera), orthonormalised
        (:func:`nearest_rotation` of the stored matrix).
    t_m2c : np.ndarray
        (3,) float64 object-to-camera translation, mm.
    """

    obj_id: int
    R_m2c: np.ndarray
    t_m2c: np.ndarray


@dataclass(frozen=True)
class FrameCamera:
    """Camera of one image (``scene_camera.json`` entry).

    Attributes
    ----------
    K : np.ndarray
        (3, 3) float64 intrinsics, px (integer pixel centres).
    depth_scale_mm : float
        Depth PNG value times this is the z-depth in mm (BOP ``depth_scale``).
    """

    K: np.ndarray
    depth_scale_mm: float


def _entry_arrays(entry: dict) -> tuple[np.ndarray, np.ndarray, int]:
    return (np.asarray(entry["cam_R_m2c"], np.float64).reshape(3, 3),
            np.asarray(entry["cam_t_m2c"], np.float64).reshape(3), int(entry["obj_id"]))


def _flat_entries(data: dict, path: Path) -> tuple[list, np.ndarray, np.ndarray, np.ndarray]:
    """(keys (im_id, inst_id), R (N, 3, 3), t (N, 3), obj_id (N,)) of every entry."""
    keys = [(im, i) for im, entries in sorted(data.items()) for i in range(len(entries))]
    try:
        flat = [data[im][i] for im, i in keys]
        R = np.array([e["cam_R_m2c"] for e in flat], np.float64).reshape(-1, 3, 3)
        t = np.array([e["cam_t_m2c"] for e in flat], np.float64).reshape(-1, 3)
        ids = np.array([int(e["obj_id"]) for e in flat], np.int64)
        if len(R) == len(t) == len(keys):
            return keys, R, t, ids
    except (KeyError, ValueError, TypeError):
        pass
    for im_id, inst_id in keys:  # locate the bad entry for the message
        try:
            _entry_arrays(data[im_id][inst_id])
        except (KeyError, ValueError, TypeError) as err:
            raise BopFormatError(f"{path}: image {im_id} instance {inst_id}: bad entry "
                                 f"({type(err).__name__}: {err})") from None
    raise BopFormatError(f"{path}: malformed ground truth")


def _check_rotations(keys: list, R: np.ndarray, t: np.ndarray, path: Path) -> None:
    finite = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
    error = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2), initial=0.0)
    det = np.linalg.det(R) if len(R) else np.zeros(0)
    bad = ~finite | ~(error <= ROTATION_TOL) | ~(det > 0)
    if bad.any():
        i = int(np.nonzero(bad)[0][0])
        im_id, inst_id = keys[i]
        raise BopFormatError(f"{path}: image {im_id} instance {inst_id}: cam_R_m2c is not a "
                             f"rotation or the pose is not finite (max |R R^T - I| = "
                             f"{error[i]:.2e}, det = {det[i]:+.3f})")


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation closest to ``R`` ((..., 3, 3)) in the Frobenius norm (SVD projection)."""
    U, _, Vt = np.linalg.svd(R)
    D = np.ones(U.shape[:-1])
    D[..., 2] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


def read_scene_gt(path: Path) -> dict[int, list[GTInstance]]:
    """``scene_gt.json``: image id -> list of instances (list index = ``inst_id``)."""
    path = Path(path)
    data = int_keys(read_json(path), path)
    keys, R, t, ids = _flat_entries(data, path)
    _check_rotations(keys, R, t, path)
    R = nearest_rotation(R) if len(R) else R
    out: dict[int, list[GTInstance]] = {im_id: [] for im_id in sorted(data)}
    for i, (im_id, _) in enumerate(keys):
        out[im_id].append(GTInstance(int(ids[i]), R[i], t[i]))
    return out


def read_scene_camera(path: Path) -> dict[int, FrameCamera]:
    """``scene_camera.json``: image id -> :class:`FrameCamera` (``depth_scale`` default 1)."""
    path = Path(path)
    out = {}
    for im, entry in int_keys(read_json(path), path).items():
        try:
            K = np.asarray(entry["cam_K"], np.float64).reshape(3, 3)
            scale = float(entry.get("depth_scale", 1.0))
        except (KeyError, ValueError, TypeError) as err:
            raise BopFormatError(f"{path}: image {im}: bad camera entry "
                                 f"({type(err).__name__}: {err})") from None
        # an all-zero K failed only after the work, as "Singular matrix" in the pose step
        if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0
                and np.allclose(K[2], [0, 0, 1])):
            raise BopFormatError(f"{path}: image {im}: cam_K {K.ravel().tolist()} is not a "
                                 f"pinhole camera (fx, fy > 0, last row 0 0 1)")
        out[im] = FrameCamera(K, scale)
    return out


def read_scene_gt_info(path: Path) -> dict[int, list[dict]]:
    """``scene_gt_info.json``: image id -> per-instance dicts (``bbox_obj`` (x, y, w, h),
    ``bbox_visib``, ``px_count_all``, ``px_count_visib``, ``visib_fract``; some may be absent)."""
    path = Path(path)
    return {im: list(v) for im, v in sorted(int_keys(read_json(path), path).items())}


def read_test_targets(path: Path) -> list[dict]:
    """BOP test target list (``test_targets_bop19.json``): dicts with int ``scene_id``,
    ``im_id``, ``obj_id``, ``inst_count``."""
    path = Path(path)
    data = read_json(path)
    keys = ("scene_id", "im_id", "obj_id", "inst_count")
    try:
        return [{k: int(t[k]) for k in keys} for t in data]
    except (KeyError, TypeError, ValueError) as err:
        raise BopFormatError(f"{path}: expected a list of {{{', '.join(keys)}}} "
                             f"({type(err).__name__}: {err})") from None


def find_models_dir(root: Path) -> Path | None:
    """First of ``root/models``, ``models_cad``, ``models_eval`` holding ``models_info.json``."""
    for name in MODELS_DIRS:
        if (Path(root) / name / "models_info.json").is_file():
            return Path(root) / name
    return None


def model_path(models_dir: Path, obj_id: int) -> Path:
    return Path(models_dir) / f"obj_{obj_id:06d}.ply"


def list_scene_ids(split_dir: Path) -> list[int]:
    """Scene ids of a split folder (sub-folders named by integers)."""
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        raise BopFormatError(f"{split_dir}: split folder not found")
    return sorted(int(p.name) for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit())


class BopScene:
    """One scene folder of a split; the JSON files are read on first use.

    ``gt`` (required), ``camera`` (required) and ``gt_info`` (``None`` when absent) follow the
    readers above; the ``*_path`` methods locate images (``None`` when absent).
    """

    def __init__(self, split_dir: Path, scene_id: int):
        self.scene_id = int(scene_id)
        self.dir = Path(split_dir) / f"{self.scene_id:06d}"
        if not self.dir.is_dir():
            raise BopFormatError(f"{self.dir}: scene {self.scene_id} not found")

    def __repr__(self) -> str:
        return f"BopScene({self.dir})"

    @cached_property
    def gt(self) -> dict[int, list[GTInstance]]:
        path = self.dir / "scene_gt.json"
        if not path.is_file():
            raise BopFormatError(f"{path}: scene {self.scene_id} has no ground truth "
                                 f"(scene_gt.json missing)")
        return read_scene_gt(path)

    @cached_property
    def camera(self) -> dict[int, FrameCamera]:
        return read_scene_camera(self.dir / "scene_camera.json")

    @cached_property
    def gt_info(self) -> dict[int, list[dict]] | None:
        path = self.dir / "scene_gt_info.json"
        return read_scene_gt_info(path) if path.is_file() else None

    def frame_camera(self, im_id: int) -> FrameCamera:
        if im_id not in self.camera:
            raise BopFormatError(f"{self.dir / 'scene_camera.json'}: no camera for image "
                                 f"{im_id} (scene {self.scene_id})")
        return self.camera[im_id]

    def instance(self, im_id: int, inst_id: int) -> GTInstance:
        entries = self.gt.get(im_id)
        if entries is None or not 0 <= inst_id < len(entries):
            raise BopFormatError(f"{self.dir / 'scene_gt.json'}: no instance {inst_id} in image "
                                 f"{im_id} (scene {self.scene_id})")
        return entries[inst_id]

    def instance_info(self, im_id: int, inst_id: int) -> dict | None:
        """The ``scene_gt_info.json`` entry of an instance, ``None`` without that file."""
        if self.gt_info is None:
            return None
        entries = self.gt_info.get(im_id, [])
        if len(entries) != len(self.gt.get(im_id, [])):
            raise BopFormatError(f"{self.dir / 'scene_gt_info.json'}: image {im_id} has "
                                 f"{len(entries)} entries, scene_gt.json has "
                                 f"{len(self.gt.get(im_id, []))}")
        return entries[inst_id]

    def _image(self, folder: str, stem: str) -> Path | None:
        for ext in IMAGE_EXTS:
            path = self.dir / folder / f"{stem}{ext}"
            if path.is_file():
                return path
        return None

    def rgb_path(self, im_id: int) -> Path | None:
        return self._image("rgb", f"{im_id:06d}") or self._image("gray", f"{im_id:06d}")

    def depth_path(self, im_id: int) -> Path | None:
        return self._image("depth", f"{im_id:06d}")

    def mask_path(self, im_id: int, inst_id: int, visible: bool = False) -> Path | None:
        return self._image("mask_visib" if visible else "mask", f"{im_id:06d}_{inst_id:06d}")

    def has_folder(self, name: str) -> bool:
        return (self.dir / name).is_dir()


def read_rgb(path: Path) -> np.ndarray:
    """Colour image as (H, W, 3) uint8, sRGB, RGB channel order (grey images are expanded)."""
    return images.read_rgb(path, BopFormatError)


def read_mask(path: Path) -> np.ndarray:
    """BOP mask (0 / 255 PNG) as (H, W) uint8 0/1."""
    image = images.read_stored(path, BopFormatError)
    if image.ndim == 3:
        image = image[..., 0]
    return (image > 0).astype(np.uint8)


def read_depth_mm(path: Path, depth_scale_mm: float) -> np.ndarray:
    """16-bit BOP depth PNG as (H, W) float64 z-depth in mm (``value * depth_scale``); 0 = none."""
    image = images.read_stored(path, BopFormatError)
    if image.ndim != 2:
        raise BopFormatError(f"{path}: depth image must have one channel, got shape {image.shape}")
    return image.astype(np.float64) * float(depth_scale_mm)
