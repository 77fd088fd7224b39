"""Boxes ``(x, y, w, h)`` px in BOP convention: overlap and non-maximum suppression (numpy)."""

from __future__ import annotations

import numpy as np


def iou(a, b) -> float:
    """Intersection over union of two boxes ``(x, y, w, h)``; 0 for boxes of no area."""
    ax, ay, aw, ah = (float(v) for v in a)
    bx, by, bw, bh = (float(v) for v in b)
    iw = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    ih = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    inter = iw * ih
    union = aw * ah + bw * bh - inter
    return inter / union if union > 0 else 0.0


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU between boxes ``a`` (N, 4) and ``b`` (M, 4), ``(x, y, w, h)`` px."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    x1 = np.maximum(a[:, None, 0], b[None, :, 0])
    y1 = np.maximum(a[:, None, 1], b[None, :, 1])
    x2 = np.minimum((a[:, 0] + a[:, 2])[:, None], (b[:, 0] + b[:, 2])[None])
    y2 = np.minimum((a[:, 1] + a[:, 3])[:, None], (b[:, 1] + b[:, 3])[None])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    union = (a[:, 2] * a[:, 3])[:, None] + (b[:, 2] * b[:, 3])[None] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_max: float, limit: int | None = None
        ) -> np.ndarray:
    """Indices of the boxes kept by greedy non-maximum suppression, best score first: a box is
    dropped when it overlaps a kept one by more than ``iou_max``; at most ``limit`` kept. Each
    kept box suppresses all the others at once (O(kept x N), vectorised)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    scores = np.asarray(scores, np.float64).reshape(-1)
    x1, y1 = b[:, 0], b[:, 1]
    x2, y2 = x1 + b[:, 2], y1 + b[:, 3]
    area = b[:, 2] * b[:, 3]
    alive = np.ones(len(b), bool)
    keep: list[int] = []
    limit = len(b) if limit is None else int(limit)
    for i in np.argsort(-scores, kind="stable"):
        if not alive[i]:
            continue
        keep.append(int(i))
        if len(keep) >= limit:
            break
        inter = (np.clip(np.minimum(x2, x2[i]) - np.maximum(x1, x1[i]), 0, None)
                 * np.clip(np.minimum(y2, y2[i]) - np.maximum(y1, y1[i]), 0, None))
        union = area + area[i] - inter
        alive &= inter <= iou_max * np.where(union > 0, union, 1.0)
        alive[i] = False
    return np.asarray(keep, np.int64)

