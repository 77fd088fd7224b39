"""Scores of training pairs and the validation Acc15 of a model during training.

:func:`pair_scores` is the (B, B) score matrix the losses take (``score`` = Sim* or Sim of the
local networks, the cosine of the global ones); :func:`validate` searches the templates of the
validation objects with the same score through the evaluation's search
(:class:`matcher.search.search_index.SearchIndex`, torch backend in float32 on every device) and
counts Acc15 by :func:`matcher.evaluation.metrics.query_errors`, the evaluation's own definition.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from matcher.evaluation.metrics import query_errors
from matcher.nets.image_input import fit, to_tensor
from matcher.search.query_rotation import best_rotation, rotate_images
from matcher.search.scoring import SIM_STAR
from matcher.search.search_index import SearchIndex
from matcher.search.similarity import grid_mask, sim, sim_star
from matcher.training.pairs import TemplateDataset
from template_bank import interrupt


def pair_scores(model, feats_q, feats_t, masks, cfg) -> torch.Tensor:
    if model.is_global:
        return F.normalize(feats_q, dim=1) @ F.normalize(feats_t, dim=1).T
    grid = grid_mask(masks, tuple(feats_t.shape[-2:]))
    if cfg["score"] == "sim_star":
        return sim_star(feats_q, feats_t, grid)
    return sim(feats_q, feats_t, grid)


def _template_features(model, index, tids, device, batch):
    t_feats, t_masks = [], []
    loader = torch.utils.data.DataLoader(TemplateDataset(index, tids, model.input_size),
                                         batch_size=batch)
    for img, mask in loader:
        interrupt.check()  # a recorded Ctrl-C stops validation too (training.loop)
        t_feats.append(model(img.to(device)))
        t_masks.append(mask.to(device))
    return torch.cat(t_feats), torch.cat(t_masks)


def _search_index(model, tf, tm, device) -> SearchIndex:
    """The validation templates as a float32 torch :class:`SearchIndex` (the evaluation's
    search; float32 on every device, as the training scores)."""
    maps = tf.float().cpu().numpy()
    if model.is_global:
        return SearchIndex(maps, backend="torch", device=device, dtype=torch.float32)
    grid = grid_mask(tm, tuple(tf.shape[-2:])).cpu().numpy()
    return SearchIndex(maps, grid, backend="torch", device=device, dtype=torch.float32)


@torch.no_grad()
def validate(model, index, val, cfg, device, batch=64) -> dict:
    """Acc15: top-1 template over all templates of the validation objects; correct when the
    object is right and the (symmetry-aware) view angle is below 15 deg. With
    ``val_query_rotations`` every query is searched under each rotation and the best-scoring
    one wins (the rule of ``matcher.eval --query-rotations``)."""
    model.eval()
    size = model.input_size
    tids = val["templates"]
    tf, tm = _template_features(model, index, tids, device, batch)
    search = _search_index(model, tf, tm, device)
    scoring = SIM_STAR if cfg["score"] == "sim_star" else SIM_STAR.replace(use_occlusion=False)
    best, gt_obj, gt_dir = [], [], []
    for qb, rows in val["queries"]:
        obj = qb.read("obj_id").astype(np.int64)
        dirs = qb.read("view_dir")
        for start in range(0, len(rows), batch):
            interrupt.check()
            r = rows[start:start + batch]
            imgs = torch.stack([fit(to_tensor(qb.read("rgb", int(i))), size) for i in r])
            imgs = imgs.to(device)
            rows_v, scores_v = [], []
            for a in cfg.get("val_query_rotations", [0.0]):
                fq = model(rotate_images(imgs, float(a)))
                hits = search.topk(fq.float().cpu().numpy(), 1, scoring=scoring)
                rows_v.append(hits.rows[:, 0])
                scores_v.append(hits.scores[:, 0])
            pick = best_rotation(np.stack(scores_v, axis=1))
            top = np.stack(rows_v, axis=1)[np.arange(len(r)), pick]
            best.append(tids[top])
            gt_obj.append(obj[r])
            gt_dir.append(dirs[r])
    model.train()
    n = int(sum(len(b) for b in best))
    if not n:
        return {"acc15": 0.0, "val_queries": 0, "val_templates": int(len(tids))}
    best = np.concatenate(best)
    errors = query_errors(index.obj[best], index.view_dir[best], np.concatenate(gt_obj),
                          np.concatenate(gt_dir), index.symmetry)
    return {"acc15": int(errors["acc15"].sum()) / n, "val_queries": n,
            "val_templates": int(len(tids))}
