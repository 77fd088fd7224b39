"""BOP's default-detections JSON: the one reader and its paired writer.

The format CNOS and the BOP challenge's default detections use (bop_toolkit, "default
detections"): a JSON list of ``{"scene_id": int, "image_id": int, "category_id": int (the
obj_id), "bbox": [x, y, w, h] (px, BOP convention: pixels x .. x + w - 1), "score": float,
"time": float (s, for the whole image)}``; other keys (``segmentation``) are ignored when read.
``matcher.detect`` writes it and ``matcher.predict --detections`` reads it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

DETECTION_KEYS = ("scene_id", "image_id", "category_id", "bbox")


@dataclass(frozen=True)
class Detection:
    """One 2D detection: image ids, object id, BOP box (x, y, w, h) px, score, time (s)."""

    scene_id: int
    im_id: int
    obj_id: int | None
    bbox: tuple[float, float, float, float]
    score: float = 1.0
    time_s: float = -1.0


def _detection(entry, i: int, path: Path, error: type[Exception]) -> Detection:
    if not isinstance(entry, dict):
        raise error(f"{path}: entry {i} is not an object; expected BOP detections "
                    f"({', '.join(DETECTION_KEYS)}, score, time)")
    missing = [k for k in DETECTION_KEYS if k not in entry]
    if missing:
        raise error(f"{path}: entry {i} lacks {missing}; expected BOP detections with "
                    f"keys {list(DETECTION_KEYS)} (+ score, time)")
    bbox = entry["bbox"]
    if (not isinstance(bbox, list) or len(bbox) != 4
            or not all(isinstance(v, int | float) and math.isfinite(v) for v in bbox)):
        raise error(f"{path}: entry {i}: bbox must be [x, y, w, h], got {bbox!r}")
    try:
        return Detection(int(entry["scene_id"]), int(entry["image_id"]),
                         int(entry["category_id"]), tuple(float(v) for v in bbox),
                         float(entry.get("score", 1.0)), float(entry.get("time", -1.0)))
    except (TypeError, ValueError) as err:
        raise error(f"{path}: entry {i}: {err}") from None


def load_detections(path, error: type[Exception] = ValueError) -> list[Detection]:
    """BOP default detections (module docstring) -> list of :class:`Detection`, file order;
    a problem raises ``error`` naming the file and entry."""
    path = Path(path)
    if not path.is_file():
        raise error(f"--detections {path}: no such file")
    try:
        data = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise error(f"{path}: not JSON ({err}); expected BOP detections") from None
    if not isinstance(data, list):
        raise error(f"{path}: expected a JSON list of BOP detections, got "
                    f"{type(data).__name__}")
    return [_detection(e, i, path, error) for i, e in enumerate(data)]


def save_detections(path, detections: list[Detection]) -> None:
    """Write ``detections`` as BOP default detections (read back by :func:`load_detections`)."""
    rows = [{"scene_id": int(d.scene_id), "image_id": int(d.im_id),
             "category_id": int(d.obj_id), "bbox": [round(float(v), 2) for v in d.bbox],
             "score": round(float(d.score), 6), "time": round(float(d.time_s), 6)}
            for d in detections]
    body = ",\n".join(" " + json.dumps(r) for r in rows)  # one detection per line
    Path(path).write_text(f"[\n{body}\n]\n" if rows else "[]\n")
