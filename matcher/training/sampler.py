"""Batch orders of the training pairs: random (the paper's) or grouped by object.

With random batches of 64 pairs drawn from a hundred objects, nearly every in-batch negative of
a query is another object: InfoNCE then teaches recognition, which the frozen ImageNet trunk
already does well (95 % on the demo's unseen objects), and little about the view, which Acc15
measures. :class:`ObjectBatchSampler` (config ``batch_objects`` > 0) fills each batch with
groups of pairs of the same object (about ``batch_size / batch_objects`` per object), so most
negatives are other views of the query's own object. This is a deviation from the paper (whose
batches are random), chosen on the validation objects (see the model card).

Both samplers are deterministic in (seed, epoch) and skip the batches a resumed run already
did (``skip_batches``), so an interrupted + resumed run sees the same batches as one that ran
through. Under DDP each process takes every ``world``-th batch.
"""

from __future__ import annotations

import numpy as np
import torch

from posekit.geometry.pose_error import angle_deg


class ResumableSampler(torch.utils.data.DistributedSampler):
    """DistributedSampler (random order per epoch and seed) that skips the first
    ``skip_batches`` batches of ``batch`` samples once (a run resumed mid-epoch)."""

    skip_batches = 0
    batch = 1

    def __iter__(self):
        order = list(super().__iter__())
        skip, self.skip_batches = self.skip_batches * self.batch, 0
        return iter(order[skip:])


class ObjectBatchSampler:
    """Batches of pair indices in which pairs come in groups of one object.

    Each epoch every object's pairs are shuffled and cut into near-equal groups of at most
    ``batch_size // objects`` (``np.array_split``, so every pair is used once per epoch); the
    groups are shuffled and packed in order into batches of at most ``batch_size`` pairs. A
    batch therefore holds ``objects`` or a few more objects; batch sizes vary by less than one
    group.
    Pass as ``DataLoader(batch_sampler=...)``.
    """

    def __init__(self, pair_objs: np.ndarray, batch_size: int, objects: int, seed: int = 0,
                 world: int = 1, rank: int = 0):
        pair_objs = np.asarray(pair_objs)
        if objects < 1 or batch_size < 2 * objects:
            raise ValueError(f"batch_objects={objects}: needs 1 <= batch_objects <= "
                             f"batch_size / 2 (= {batch_size // 2}), so each object brings "
                             f"at least 2 pairs")
        self.batch_size, self.per = int(batch_size), int(batch_size) // int(objects)
        self.seed, self.world, self.rank = int(seed), int(world), int(rank)
        self.groups_of = [np.flatnonzero(pair_objs == o) for o in np.unique(pair_objs)]
        self.skip_batches = 0
        self.set_epoch(0)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        self._batches = self._plan(epoch)

    def _plan(self, epoch: int) -> list[np.ndarray]:
        rng = np.random.default_rng([self.seed, epoch])
        groups = []
        for pairs in self.groups_of:
            pairs = rng.permutation(pairs)
            groups += np.array_split(pairs, -(-len(pairs) // self.per))  # ceil: <= per each
        batches, current, size = [], [], 0
        for g in (groups[i] for i in rng.permutation(len(groups))):
            if size + len(g) > self.batch_size:
                batches.append(np.concatenate(current))
                current, size = [], 0
            current.append(g)
            size += len(g)
        if size >= 2:
            batches.append(np.concatenate(current))
        usable = len(batches) - len(batches) % self.world  # the same count on every process
        return batches[self.rank:usable:self.world]

    def __len__(self) -> int:
        return len(self._batches)

    def __iter__(self):
        skip, self.skip_batches = self.skip_batches, 0
        for batch in self._batches[skip:]:
            yield [int(i) for i in batch]


def negatives_to_ignore(tids: torch.Tensor, obj: np.ndarray, view_dir: np.ndarray,
                        min_deg: float | None,
                        columns: torch.Tensor | None = None) -> torch.Tensor | None:
    """``(B, M)`` bool: template j is no negative for pair i (besides i's own positive).

    ``tids (B,)``: the pairs' positive templates; ``columns (M,)``: the templates scored
    against every query (default ``tids``; with hard negatives ``tids`` then theirs). Template
    j is left out of pair i's denominator when it is the same template as i's positive, or
    (``min_deg`` not None) a template of the same object whose view is within ``min_deg``
    degrees of i's positive: such a template is a correct answer for query i (Acc15 counts it
    right), not a negative. ``min_deg`` None keeps the paper's loss (every other pair a
    negative) apart from identical templates, which are never negatives.
    """
    t = tids.cpu().numpy().astype(np.int64)
    c = t if columns is None else columns.cpu().numpy().astype(np.int64)
    same = t[:, None] == c[None, :]
    if min_deg is not None:
        # Angles only for the same-object pairs: no (B, M, 3) intermediate.
        rows, cols = np.nonzero(obj[t][:, None] == obj[c][None, :])
        close = angle_deg(view_dir[t[rows]], view_dir[c[cols]]) < float(min_deg)
        same[rows[close], cols[close]] = True
    np.fill_diagonal(same, False)  # the first B columns: the positives
    if not same.any():
        return None
    return torch.from_numpy(same).to(tids.device)
