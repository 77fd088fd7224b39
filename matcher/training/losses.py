"""Training losses: InfoNCE over in-batch pairs (Sec. 3.2) and the triplet + pairwise baseline.

``scores`` is a ``(B, B)`` similarity matrix between the B queries and the B templates of a
batch, ``scores[i, i]`` the positive pair (query i and its nearest template), optionally
followed by columns of extra negatives (``(B, B + B k)``: the hard negatives).

* InfoNCE, temperature ``tau`` = 0.1. The paper's Eq. 3 leaves the positive out of the
  denominator, ``-log(exp(s_ii / tau) / sum_{j != i} exp(s_ij / tau))``; the common variant (and
  the reference code) is the cross-entropy that includes it. ``exclude_positive`` selects.
* Wohlhart & Lepetit (CVPR 2015), the baseline rows of Table 2, on global descriptors:
  triplet ``max(0, 1 - d(a, -) / (d(a, +) + margin))`` with squared distances, plus the
  pairwise term ``d(a, +)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

DEFAULT_TAU = 0.1


def info_nce(scores: torch.Tensor, tau: float = DEFAULT_TAU,
             exclude_positive: bool = True, ignore: torch.Tensor | None = None) -> torch.Tensor:
    """Mean InfoNCE loss of a ``(B, M)`` score matrix (``M >= B``) whose first B columns are
    the pairs' templates (diagonal: the positives) and whose other columns are extra negatives
    of every query (``training.hard_negatives``).

    ``ignore``: optional ``(B, M)`` bool, True where template j is no negative of query i
    (the same template as i's positive, or a view close to it: ``training.sampler``); those
    entries leave the denominator. The diagonal must be False."""
    if scores.ndim != 2 or scores.shape[1] < scores.shape[0]:
        raise ValueError(f"info_nce expects a (B, M >= B) score matrix whose diagonal holds "
                         f"the positives, got {tuple(scores.shape)}")
    if scores.shape[0] < 2:
        raise ValueError("info_nce needs at least 2 pairs per batch (negatives come from the "
                         "other pairs)")
    logits = scores / tau
    positive = logits.diagonal()
    if ignore is not None:
        if ignore.shape != scores.shape or bool(ignore.diagonal().any()):
            raise ValueError("info_nce: ignore must be shaped like scores with a False diagonal")
        logits = logits.masked_fill(ignore, float("-inf"))
    if exclude_positive:
        eye = torch.eye(*scores.shape, dtype=torch.bool, device=scores.device)
        denominator = torch.logsumexp(logits.masked_fill(eye, float("-inf")), dim=1)
        return (denominator - positive).mean()
    target = torch.arange(len(scores), device=scores.device)
    return F.cross_entropy(logits, target)


def triplet_pairwise(anchor: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor,
                     margin: float = 0.01) -> torch.Tensor:
    """Wohlhart & Lepetit's loss on ``(B, D)`` descriptors: mean triplet + pairwise terms."""
    d_pos = (anchor - positive).pow(2).sum(1)
    d_neg = (anchor - negative).pow(2).sum(1)
    triplet = torch.clamp(1.0 - d_neg / (d_pos + margin), min=0.0)
    return (triplet + d_pos).mean()
