"""The inputs of ``matcher.detect`` (and of ``matcher.predict`` without boxes), checked first.

``K`` (3, 3) px; images (H, W, 3) uint8 RGB. Every problem raises ``DetectError`` naming the
argument or file (exit 2 in the command), before any work.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from matcher.data.arguments import parse_K
from matcher.data.images import read_hw
from template_bank import Bank


class DetectError(ValueError):
    """Bad input of matcher.detect; the message names the file or argument."""


def parse_range(text: str, what: str) -> list[float]:
    """``MIN,MAX`` (two positive numbers, MIN <= MAX) -> ``[MIN, MAX]``."""
    try:
        lo, hi = (float(v) for v in str(text).split(","))
    except ValueError:
        raise DetectError(f"{what}: expected MIN,MAX (two numbers), got {text!r}") from None
    if not 0 < lo <= hi < float("inf"):
        raise DetectError(f"{what}: expected 0 < MIN <= MAX, got {text!r}")
    return [lo, hi]


def check_K_fits(K: np.ndarray, hw: tuple[int, int], what: str) -> None:
    """Refuse an image whose size K cannot describe: its principal point outside the image
    (e.g. the K of a 1280 x 960 camera given with a 640 x 480 photo)."""
    h, w = hw
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if not (0 <= cx <= w - 1 and 0 <= cy <= h - 1):
        raise DetectError(f"{what}: the principal point ({cx:g}, {cy:g}) of K lies outside the "
                          f"{w}x{h} image: is K that of another image size?")


def bank_objects(paths, error: type[Exception] = DetectError) -> set[int]:
    """The objects of the template banks; a missing file, a query set or a bank whose first
    template of an object has an empty mask (no silhouette to detect or to box-crop) is
    refused with ``error`` (``matcher.predict`` passes its own)."""
    have = set()
    for p in paths:
        if not Path(p).is_file():
            raise error(f"--bank {p}: no such file")
        with Bank(p) as bank:
            if bank.kind != "templates":
                raise error(f"--bank {p}: holds {bank.kind}, not templates")
            for obj in bank.object_ids:
                first = bank.rows_of(obj).start
                if not bank.read("mask", slice(first, first + 1)).any():
                    raise error(f"--bank {p}: object {obj}: its templates' masks are empty; "
                                f"detection and box crops need the silhouettes")
            have |= set(bank.object_ids)
    return have


def _bop_images(split: Path) -> list[dict]:
    from matcher.data.bop import BopScene, list_scene_ids

    if not split.is_dir():
        raise DetectError(f"--bop {split}: not a folder")
    images = []
    for scene_id in list_scene_ids(split):
        scene = BopScene(split, scene_id)
        for im_id in sorted(scene.camera):
            path = scene.rgb_path(im_id)
            if path is None:
                raise DetectError(f"--bop {split}: scene {scene_id}: no rgb image {im_id}")
            images.append({"path": path, "K": np.asarray(scene.frame_camera(im_id).K),
                           "scene_id": scene_id, "im_id": im_id,
                           "what": f"{path} (scene_camera.json)"})
    if not images:
        raise DetectError(f"--bop {split}: no scene folder with images")
    return images


def detection_images(args) -> tuple[list[dict], list[int]]:
    """Every image to search (path, K, ids) and the objects to detect, all checked."""
    from matcher.detection.line2d import linemod

    try:  # OpenCV's contrib build, checked before any work
        linemod()
    except ImportError as err:
        raise DetectError(str(err)) from None
    have = bank_objects(args.bank)
    obj_ids = sorted(have) if not args.obj_id else [int(o) for o in args.obj_id]
    missing = [o for o in obj_ids if o not in have]
    if missing:
        raise DetectError(f"--obj-id {missing}: not in the banks (objects {sorted(have)})")
    if args.bop:
        images = _bop_images(Path(args.bop))
    else:
        K = parse_K(args.K, DetectError)
        images = [{"path": Path(args.image), "K": K, "scene_id": args.scene_id,
                   "im_id": args.im_id, "what": "--image / --K"}]
    for im in images:  # sizes from the headers: nothing decoded yet
        check_K_fits(im["K"], read_hw(im["path"], DetectError), im["what"])
    return images, obj_ids
