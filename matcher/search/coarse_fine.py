"""Coarse-to-fine template search (an option of ``SearchIndex.topk``, ``plan=``).

Why: the exhaustive search costs one pass over the whole store per query, linear in the bank
(92,232 templates for T-LESS's dense sphere). Neighbouring templates (close views, close in-plane
angles: the 36 in-plane variants of a view are rotations of one render) score alike, so the
search can score a coarse subset first, keep the best ``keep`` coarse templates of each query,
and score only their neighbourhoods on the fine level. The result is the best template among
the coarse rows and the refined rows; it can differ from the exhaustive top-1 when the true best
template is not in the neighbourhood of any kept coarse candidate (``benchmarks/search.py`` and
``tests/test_search_coarse.py`` measure that recall).

A plan is data, not code: ``coarse`` rows and, in CSR form, the fine rows each coarse row stands
for. :func:`view_inplane_plan` builds one from each row's view direction and in-plane step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posekit.geometry.pose_error import angle_deg


@dataclass(frozen=True)
class CoarseToFine:
    coarse: np.ndarray  # (M,) int64 index rows scored first
    indptr: np.ndarray  # (M + 1,) int64: fine rows of coarse[m] are fine[indptr[m]:indptr[m+1]]
    fine: np.ndarray  # int64 index rows
    keep: int = 64  # coarse candidates refined per query (8-32 lost 1-8 % on real features)

    def refine_rows(self, best: np.ndarray) -> np.ndarray:
        """Sorted unique fine rows of coarse candidates ``best`` (positions into ``coarse``)."""
        parts = [self.fine[self.indptr[m]:self.indptr[m + 1]] for m in best]
        return np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)

    def restricted(self, rows: np.ndarray, n: int) -> CoarseToFine:
        """The plan within ``rows`` of an n-row index (e.g. one object's templates)."""
        inside = np.zeros(n, bool)
        inside[rows] = True
        keep_c = inside[self.coarse]
        lengths = np.diff(self.indptr)[keep_c]
        starts = self.indptr[:-1][keep_c]
        parts = [self.fine[s:s + ln] for s, ln in zip(starts, lengths, strict=True)]
        parts = [p[inside[p]] for p in parts]
        indptr = np.concatenate([[0], np.cumsum([len(p) for p in parts])]).astype(np.int64)
        fine = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        return CoarseToFine(self.coarse[keep_c], indptr, fine.astype(np.int64), self.keep)


def cover_views(dirs: np.ndarray, spacing_deg: float) -> np.ndarray:
    """Greedy subset of views such that every view is within ``spacing_deg`` of a kept one."""
    cos_r = np.cos(np.radians(spacing_deg))
    covered = np.zeros(len(dirs), bool)
    kept = []
    for v in range(len(dirs)):
        if not covered[v]:
            kept.append(v)
            covered |= dirs @ dirs[v] >= cos_r
    return np.asarray(kept, np.int64)


def mean_spacing_deg(dirs: np.ndarray) -> float:
    """Mean angle to the nearest other view."""
    cos = dirs @ dirs.T
    np.fill_diagonal(cos, -np.inf)
    return float(angle_deg(dirs, dirs[cos.argmax(1)]).mean())


def view_inplane_plan(dirs: np.ndarray, view: np.ndarray, inplane: np.ndarray, n_inplane: int,
                      *, inplane_step: int = 3, view_spacing_deg: float | None = None,
                      radius_deg: float | None = None, inplane_radius: int | None = None,
                      keep: int = 64) -> CoarseToFine:
    """A plan for a bank of views ``dirs (V, 3)`` x ``n_inplane`` in-plane steps.

    Row r is view ``view[r]`` at in-plane step ``inplane[r]``. Coarse rows: every
    ``inplane_step``-th in-plane step of the views kept by :func:`cover_views` at
    ``view_spacing_deg`` (None: every view). A coarse row (v, k) stands for the rows whose view
    is within ``radius_deg`` of v (default 1.5 x the coarse view spacing, or 1.5 x the mean
    neighbour spacing) and whose step is within ``inplane_radius`` (default ``inplane_step``)
    of k, cyclically.
    """
    view, inplane = np.asarray(view, np.int64), np.asarray(inplane, np.int64)
    table = np.full((len(dirs), n_inplane), -1, np.int64)
    table[view, inplane] = np.arange(len(view))
    coarse_views = (np.arange(len(dirs)) if view_spacing_deg is None
                    else cover_views(dirs, view_spacing_deg))
    spacing = view_spacing_deg if view_spacing_deg is not None else mean_spacing_deg(dirs)
    radius = np.radians(radius_deg if radius_deg is not None else 1.5 * spacing)
    r_steps = inplane_step if inplane_radius is None else inplane_radius
    steps = np.arange(-r_steps, r_steps + 1)
    coarse, parts = [], []
    for v in coarse_views:
        near = np.flatnonzero(dirs @ dirs[v] >= np.cos(radius))
        for k in range(0, n_inplane, inplane_step):
            if table[v, k] < 0:
                continue
            rows = table[near[:, None], (k + steps[None]) % n_inplane].ravel()
            coarse.append(table[v, k])
            parts.append(rows[rows >= 0])
    indptr = np.concatenate([[0], np.cumsum([len(p) for p in parts])]).astype(np.int64)
    return CoarseToFine(np.asarray(coarse, np.int64), indptr, np.concatenate(parts), keep)


def plan_from_poses(obj: np.ndarray, view_dir: np.ndarray, inplane_deg: np.ndarray, *,
                    inplane_step: int = 3, view_factor: float | None = None,
                    radius_factor: float = 1.5, inplane_radius: int | None = None,
                    keep: int = 64) -> CoarseToFine:
    """A plan for an index of template rows with poses (``matcher.data.template_table``
    columns): one :func:`view_inplane_plan` per object (another object's templates are never
    a view's neighbours), views = the distinct ``view_dir`` of the object, in-plane steps =
    its distinct ``inplane_deg`` in order; ``view_factor``: coarse views cover at that many
    times the object's mean view spacing (None: every view); neighbours within
    ``radius_factor`` x the coarse spacing and ``inplane_radius`` steps."""
    coarse, fine, lengths = [], [], []
    for o in np.unique(obj):
        rows = np.flatnonzero(obj == o)
        dirs, view = np.unique(np.round(view_dir[rows], 6), axis=0, return_inverse=True)
        dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        angles, inplane = np.unique(np.round(inplane_deg[rows] % 360, 3), return_inverse=True)
        mean = mean_spacing_deg(dirs) if len(dirs) > 1 else 180.0
        spacing = None if view_factor is None else view_factor * mean
        p = view_inplane_plan(dirs, view.ravel(), inplane.ravel(), len(angles),
                              inplane_step=min(inplane_step, len(angles)),
                              view_spacing_deg=spacing, keep=keep,
                              radius_deg=radius_factor * (spacing or mean),
                              inplane_radius=inplane_radius)
        coarse.append(rows[p.coarse])
        fine.append(rows[p.fine])
        lengths.append(np.diff(p.indptr))
    indptr = np.concatenate([[0], np.cumsum(np.concatenate(lengths))]).astype(np.int64)
    return CoarseToFine(np.concatenate(coarse), indptr, np.concatenate(fine), keep)
