"""Hard negatives: templates of the positive's own object at the neighbouring views.

With in-batch negatives only (paper Sec. 3.2), a query's negatives are the other pairs'
templates: nearly always other objects, or (``batch_objects``) other views of its object drawn
at random, mostly far from its own. Acc15 asks more: to tell the view within 15 deg from the
next ones. The diagnosis of the shipped model (``matcher/pretrained/*/MODEL_CARD.md``) found
most misses of the right object between 15 and 30 deg. ``hard_negatives = k`` gives every
pair the k templates of its positive's object and in-plane angle whose views are nearest to
the positive's but at least ``hard_negative_min_deg`` away (on a level-2 sphere: the ring of
neighbours about 15 deg off); they are scored against every query of the batch as extra
columns of the InfoNCE matrix (``training.losses.info_nce``). A deviation from the paper.
"""

from __future__ import annotations

import numpy as np

from matcher.data.template_table import TemplateTable
from matcher.nets.image_input import DataError
from posekit.geometry.pose_error import angle_deg, circular_diff_deg


def neighbour_views(index: TemplateTable, positives: np.ndarray, k: int,
                    min_deg: float) -> np.ndarray:
    """``(P, k)`` int64 template ids: for each positive template id, the k templates of its
    object and in-plane angle at the nearest views at least ``min_deg`` from its view (nearest
    first; an object with fewer such views repeats them). Raises DataError naming an object
    that has none."""
    positives = np.asarray(positives, np.int64)
    out = np.empty((len(positives), k), np.int64)
    table: dict[int, np.ndarray] = {}
    for i, t in enumerate(positives):
        t = int(t)
        if t not in table:
            same_roll = circular_diff_deg(index.inplane_deg, index.inplane_deg[t]) < 1e-3
            cand = np.flatnonzero((index.obj == index.obj[t]) & same_roll)
            ang = angle_deg(index.view_dir[cand], index.view_dir[t])
            far = ang >= min_deg
            if not far.any():
                raise DataError(f"hard_negatives: object {int(index.obj[t])} has no template "
                                f"{min_deg:g} deg or more from its template {t}'s view "
                                f"(hard_negative_min_deg)")
            order = cand[far][np.argsort(ang[far], kind="stable")]
            table[t] = np.resize(order, k)  # fewer than k: repeated in order
        out[i] = table[t]
    return out
