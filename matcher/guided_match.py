"""Guided matching of template points to a query's feature map under a pose guess (the
correspondences of ``matcher.refine``'s PnP)."""

from __future__ import annotations

import numpy as np


def _parabola_offsets(feats_t: np.ndarray, q: np.ndarray, cell: np.ndarray, h: int, w: int
                      ) -> np.ndarray:
    """(P, 2) sub-cell offsets (x, y) in cells, in [-0.5, 0.5], of the similarity peak of each
    point at its best cell ``cell`` (flat index into the (h, w) grid ``q``: (h * w, C))."""
    ci, cj = cell // w, cell % w
    out = np.zeros((len(cell), 2))
    centre = np.einsum("pc,pc->p", feats_t, q[cell])
    for axis, (di, dj) in enumerate(((0, 1), (1, 0))):
        lo_i, lo_j = (ci - di).clip(0, h - 1), (cj - dj).clip(0, w - 1)
        hi_i, hi_j = (ci + di).clip(0, h - 1), (cj + dj).clip(0, w - 1)
        lo = np.einsum("pc,pc->p", feats_t, q[lo_i * w + lo_j])
        hi = np.einsum("pc,pc->p", feats_t, q[hi_i * w + hi_j])
        curv = lo - 2 * centre + hi
        inside = (lo_i * w + lo_j != cell) & (hi_i * w + hi_j != cell) & (curv < -1e-6)
        off = np.where(inside, 0.5 * (lo - hi) / np.where(inside, curv, -1.0), 0.0)
        out[:, axis] = np.clip(off, -0.5, 0.5)
    return out


def guided_matches(feats_t, X_m, qmap, stride, K, R, t, radius_px, subpixel: bool = False):
    """Guided matches: (3D points (M, 3) mm, query pixels (M, 2)) under the pose (R, t):
    each point of ``X_m`` (features ``feats_t`` (P, C), unit norm) projected by ``K`` with
    (R, t) into the (C, h, w) unit-norm query map ``qmap`` (cells of ``stride`` px) is matched
    to the cell of highest cosine within ``radius_px`` of its projection; a cell claimed by
    several points goes to the most similar. ``subpixel``: the position refined by a parabola
    through the similarities of the cell's 4 neighbours."""
    C, h, w = qmap.shape
    P = (X_m @ R.T + t) @ K.T
    front = P[:, 2] > 1e-6
    uv = P[:, :2] / np.where(front, P[:, 2], 1.0)[:, None]
    r = int(np.ceil(radius_px / stride))
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    ci = np.rint((uv[:, 1] + 0.5) / stride - 0.5).astype(int)[:, None] + dy.reshape(1, -1)
    cj = np.rint((uv[:, 0] + 0.5) / stride - 0.5).astype(int)[:, None] + dx.reshape(1, -1)
    cu, cv = (cj + 0.5) * stride - 0.5, (ci + 0.5) * stride - 0.5
    valid = ((cu - uv[:, :1]) ** 2 + (cv - uv[:, 1:]) ** 2 <= radius_px ** 2) & \
        (ci >= 0) & (ci < h) & (cj >= 0) & (cj < w) & front[:, None]
    flat = (ci.clip(0, h - 1) * w + cj.clip(0, w - 1))
    q = qmap.reshape(C, -1).T  # (h * w, C)
    sim = np.einsum("pc,pkc->pk", feats_t, q[flat])
    sim = np.where(valid, sim, -np.inf)
    best = sim.argmax(axis=1)
    score = sim[np.arange(len(best)), best]
    cell = flat[np.arange(len(best)), best]
    keep = np.isfinite(score)
    # one point per query cell: the most similar claimant keeps it
    order = np.lexsort((-score, cell))
    first = np.ones(len(order), bool)
    first[1:] = cell[order][1:] != cell[order][:-1]
    unique = np.zeros(len(best), bool)
    unique[order[first]] = True
    keep &= unique
    pix = np.stack([(cell % w + 0.5) * stride - 0.5, (cell // w + 0.5) * stride - 0.5], 1)
    if subpixel:
        pix = pix + stride * _parabola_offsets(feats_t, q, cell, h, w)
    return (np.ascontiguousarray(X_m[keep], np.float64),
            np.ascontiguousarray(pix[keep], np.float64))
