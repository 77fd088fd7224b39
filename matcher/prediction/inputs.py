"""The inputs of ``matcher.predict``: K and boxes on the command line, images, BOP detections.

Conventions: ``K`` (3, 3) float64 intrinsics in px (integer pixel centres, OpenCV / BOP);
boxes ``(x, y, w, h)`` in px, BOP convention (the box covers pixels x .. x + w - 1, see
``posekit.geometry.crops``); images (H, W, 3) uint8 RGB.

Detections (``--detections``) are BOP's default-detection JSON, as written by CNOS and the BOP
challenge's default detections: a list of ``{"scene_id": int, "image_id": int, "category_id":
int (the obj_id), "bbox": [x, y, w, h], "score": float, "time": float (s, per image)}``; other
keys (``segmentation``) are ignored. Every problem raises ``PredictError`` naming the argument
or file (exit 2 in the command).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from matcher.data.images import read_hw, read_rgb

DETECTION_KEYS = ("scene_id", "image_id", "category_id", "bbox")


class PredictError(ValueError):
    """Bad input of matcher.predict; the message names the file or argument."""


@dataclass(frozen=True)
class Detection:
    """One 2D detection: image ids, object id, BOP box (x, y, w, h) px, score, time (s)."""

    scene_id: int
    im_id: int
    obj_id: int | None
    bbox: tuple[float, float, float, float]
    score: float = 1.0
    time_s: float = -1.0


def _numbers(text: str, n: int, what: str) -> list[float]:
    try:
        values = [float(v) for v in str(text).replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise PredictError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise PredictError(f"{what}: expected {n} finite comma-separated numbers, got {text!r}")
    return values


def parse_K(text: str) -> np.ndarray:
    """``--K fx,fy,cx,cy`` (px) -> (3, 3) float64 intrinsics."""
    fx, fy, cx, cy = _numbers(text, 4, "--K fx,fy,cx,cy")
    if fx <= 0 or fy <= 0:
        raise PredictError(f"--K: focal lengths must be > 0, got fx={fx}, fy={fy}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def parse_box(text: str) -> tuple[float, float, float, float]:
    """``--box x,y,w,h`` (px, BOP convention) -> a tuple of 4 floats."""
    x, y, w, h = _numbers(text, 4, "--box x,y,w,h")
    return (x, y, w, h)


def check_box(box, image_hw: tuple[int, int], what: str) -> None:
    """Refuse a box of zero size or one that leaves the image (by more than one pixel)."""
    x, y, w, h = (float(v) for v in box)
    height, width = image_hw
    if not (w > 0 and h > 0):
        raise PredictError(f"{what}: box {list(box)} has zero size (w and h must be > 0)")
    if x < -1 or y < -1 or x + w > width + 1 or y + h > height + 1:
        raise PredictError(f"{what}: box {list(box)} is outside the {width}x{height} image "
                           f"(x + w <= {width}, y + h <= {height}, x, y >= 0)")


def read_image(path) -> np.ndarray:
    """An image file as (H, W, 3) uint8 RGB (grey and RGBA converted)."""
    return read_rgb(path, PredictError)


def image_hw(path) -> tuple[int, int]:
    """(height, width) of an image file from its header (the pixels are not decoded): the
    boxes are checked before any work, the image is read once when it is processed."""
    return read_hw(path, PredictError)


def _detection(entry, i: int, path: Path) -> Detection:
    if not isinstance(entry, dict):
        raise PredictError(f"{path}: entry {i} is not an object; expected BOP detections "
                           f"({', '.join(DETECTION_KEYS)}, score, time)")
    missing = [k for k in DETECTION_KEYS if k not in entry]
    if missing:
        raise PredictError(f"{path}: entry {i} lacks {missing}; expected BOP detections with "
                           f"keys {list(DETECTION_KEYS)} (+ score, time)")
    bbox = entry["bbox"]
    if (not isinstance(bbox, list) or len(bbox) != 4
            or not all(isinstance(v, int | float) and math.isfinite(v) for v in bbox)):
        raise PredictError(f"{path}: entry {i}: bbox must be [x, y, w, h], got {bbox!r}")
    try:
        return Detection(int(entry["scene_id"]), int(entry["image_id"]),
                         int(entry["category_id"]), tuple(float(v) for v in bbox),
                         float(entry.get("score", 1.0)), float(entry.get("time", -1.0)))
    except (TypeError, ValueError) as err:
        raise PredictError(f"{path}: entry {i}: {err}") from None


def read_detections(path) -> list[Detection]:
    """BOP default detections (module docstring) -> list of :class:`Detection`, file order."""
    path = Path(path)
    if not path.is_file():
        raise PredictError(f"--detections {path}: no such file")
    try:
        data = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise PredictError(f"{path}: not JSON ({err}); expected BOP detections") from None
    if not isinstance(data, list):
        raise PredictError(f"{path}: expected a JSON list of BOP detections, got "
                           f"{type(data).__name__}")
    return [_detection(e, i, path) for i, e in enumerate(data)]
