"""The inputs of ``matcher.predict``: K and boxes on the command line, images, BOP detections.

Conventions: ``K`` (3, 3) float64 intrinsics in px (integer pixel centres, OpenCV / BOP);
boxes ``(x, y, w, h)`` in px, BOP convention (the box covers pixels x .. x + w - 1, see
``posekit.geometry.crops``); images (H, W, 3) uint8 RGB.

Detections (``--detections``) are BOP's default-detection JSON
(``matcher.detection.bop_detections``: CNOS's, the BOP challenge's, ``matcher.detect``'s). Every
problem raises ``PredictError`` naming the argument or file (exit 2 in the command).
"""

from __future__ import annotations

import numpy as np

from matcher.data import arguments
from matcher.data.images import read_hw, read_rgb
from matcher.detection.bop_detections import Detection, load_detections


class PredictError(ValueError):
    """Bad input of matcher.predict; the message names the file or argument."""


def parse_K(text: str) -> np.ndarray:
    """``--K fx,fy,cx,cy`` (px) -> (3, 3) float64 intrinsics."""
    return arguments.parse_K(text, PredictError)


def parse_box(text: str) -> tuple[float, float, float, float]:
    """``--box x,y,w,h`` (px, BOP convention) -> a tuple of 4 floats."""
    x, y, w, h = arguments.numbers(text, 4, "--box x,y,w,h", PredictError)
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


def read_detections(path) -> list[Detection]:
    """BOP default detections (``matcher.detection.bop_detections``), errors as
    ``PredictError``."""
    return load_detections(path, PredictError)
