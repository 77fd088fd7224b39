"""Boxes drawn over a photo, and PNG files: the overlays of ``matcher.detect`` and the box part
of ``matcher.predict``'s (``matcher.prediction.overlay``). Images are (H, W, 3) uint8 RGB;
boxes ``(x, y, w, h)`` px, BOP convention."""

from __future__ import annotations

import cv2
import numpy as np

COLOURS = [(255, 64, 64), (64, 220, 64), (64, 160, 255), (255, 200, 0), (255, 0, 255),
           (0, 255, 255)]


def draw_box(img: np.ndarray, box, label: str, colour, thickness: int = 1) -> None:
    """``box`` and ``label`` above it, drawn into ``img`` in place."""
    x, y, w, h = (int(round(v)) for v in box)
    cv2.rectangle(img, (x, y), (x + w - 1, y + h - 1), colour, thickness)
    cv2.putText(img, label, (x, max(12, y - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1,
                cv2.LINE_AA)


def boxes_image(rgb: np.ndarray, found) -> np.ndarray:
    """A copy of ``rgb`` with each detection (``obj_id``, ``bbox``, ``score``) boxed."""
    img = np.ascontiguousarray(rgb.copy())
    for i, d in enumerate(found):
        draw_box(img, d.bbox, f"obj {d.obj_id} {d.score:.2f}", COLOURS[i % len(COLOURS)], 2)
    return img


def save_png(path, img: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(img).save(path)
