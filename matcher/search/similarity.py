"""The paper's masked local similarities, vectorised over queries x templates (Sec. 3.2-3.3).

Features are local feature maps ``(N, C, H, W)`` (float32 or float16, any device); masks are the
templates' masks on the same ``H x W`` grid, ``(T, H, W)``, 0/1 (see :func:`grid_mask` for the
one rule that maps an image mask to the grid, shared by training and search).

* ``Sim`` (Eq. 4): ``Sim(q, t) = 1/|M_t| * sum_{i in M_t} S_i``, ``S_i = cos(q_i, t_i)``, the
  per-cell cosine similarity averaged over the template's mask cells.
* ``Sim*`` (Eq. 6): ``1/|M_t| * sum_{i in M_t} 1[S_i > delta] * S_i``: cells whose similarity is
  at most ``delta`` (default 0.2; strictly greater counts) are treated as occluded and ignored,
  still divided by the number of mask cells as in the paper. A search takes these choices as
  one ``matcher.search.scoring.Scoring`` (delta's range and default are stated there).

A template with an empty mask scores 0 (there is nothing to compare). The computations never
materialise an ``(Q, T, C, H, W)`` tensor: ``Sim`` is one matrix product of the flattened,
normalised maps (the masked sum of per-cell dot products is a dot product of masked maps), and
``Sim*`` is a batched product over cells, chunked over templates so that memory stays at
``Q * chunk * H * W`` scores.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from matcher.search.scoring import DEFAULT_DELTA, check_delta

__all__ = ["DEFAULT_DELTA", "check_delta", "grid_mask", "normalize", "sim", "sim_star",
           "similarity"]  # the first two live in matcher.search.scoring; scripts import them here

DEFAULT_CHUNK = 1024  # templates per block of Sim*


def normalize(features: torch.Tensor) -> torch.Tensor:
    """Unit-normalise ``(N, C, H, W)`` feature maps along C (zero vectors stay zero)."""
    return F.normalize(features, dim=1, eps=1e-8)


def grid_mask(mask: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Map image masks ``(N, H, W)`` (0/1, any dtype) to the feature grid ``(N, h, w)`` float.

    The rule of the reference code: resize (area average) and keep a cell when any part of it is
    covered (``> 0``). Training and search both use this function.
    """
    pooled = F.adaptive_avg_pool2d(mask[:, None].float(), grid)[:, 0]
    return (pooled > 0).float()


def _flat(features: torch.Tensor) -> torch.Tensor:
    return normalize(features).flatten(2)  # (N, C, HW)


def sim(queries: torch.Tensor, templates: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """Eq. 4 for every (query, template) pair: ``(Q, C, H, W) x (T, C, H, W) -> (Q, T)``."""
    q = _flat(queries).flatten(1)  # (Q, C*HW)
    m = masks.flatten(1).to(templates.dtype)  # (T, HW)
    t = (_flat(templates) * m[:, None]).flatten(1)  # (T, C*HW)
    count = m.sum(1)
    scores = q @ t.T
    return torch.where(count > 0, scores / count.clamp(min=1), torch.zeros_like(scores))


def sim_star(queries: torch.Tensor, templates: torch.Tensor, masks: torch.Tensor,
             delta: float = DEFAULT_DELTA, chunk: int = DEFAULT_CHUNK) -> torch.Tensor:
    """Eq. 6 for every (query, template) pair: ``(Q, C, H, W) x (T, C, H, W) -> (Q, T)``."""
    q = _flat(queries).permute(2, 0, 1)  # (HW, Q, C): cells as the batch of a bmm
    out = []
    for start in range(0, len(templates), chunk):
        t = _flat(templates[start:start + chunk]).permute(2, 1, 0)  # (HW, C, t)
        m = masks[start:start + chunk].flatten(1).to(q.dtype)  # (t, HW)
        cells = torch.bmm(q, t)  # (HW, Q, t) per-cell cosine similarities
        kept = torch.where(cells > delta, cells, torch.zeros_like(cells))
        total = torch.einsum("iqt,ti->qt", kept, m)
        count = m.sum(1)
        out.append(torch.where(count > 0, total / count.clamp(min=1), torch.zeros_like(total)))
    return torch.cat(out, dim=1) if out else queries.new_zeros(len(queries), 0)


def similarity(queries: torch.Tensor, templates: torch.Tensor, masks: torch.Tensor, *,
               use_mask: bool = True, use_occlusion: bool = True,
               delta: float = DEFAULT_DELTA) -> torch.Tensor:
    """Sim* (default), Sim (``use_occlusion=False``), or either without the template mask M
    (``use_mask=False``: every cell counts), the paper's ablation switches."""
    if not use_mask:
        masks = torch.ones_like(masks)
    if use_occlusion:
        return sim_star(queries, templates, masks, delta)
    return sim(queries, templates, masks)
