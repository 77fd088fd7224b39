"""Training pairs from template banks and query sets (template_bank.Bank, lazy and fork-safe).

Positive pair (Sec. 3.2): a query and the template of the same object whose viewpoint is
nearest (``posekit.geometry.sphere.nearest_view`` on ``view_dir``), accepted only within
``max_positive_deg`` (5 deg). In-plane: a query without ``inplane_deg`` (or with 0, LINEMOD's
up-aligned crops) is matched to templates with ``inplane_deg == 0``; a query with a non-zero
in-plane angle is matched to the nearest (view, in-plane) template. Queries without a positive
are counted and dropped.

``align_inplane`` (a deviation; for banks without in-plane templates and rolled query crops):
the positive template is turned by the residual in-plane angle (query minus template, deg,
``matcher.search.query_rotation.rotate_images``, the bank's convention), so that query and
template cells align as a template of the query's own roll would; at test time the query is
searched under a few rotations instead (``matcher.eval --query-rotations``).

Self-pairs: ``--queries`` may be a *template* bank; a query is then an (augmented) template and
its positive the nearest OTHER template of the same object and in-plane angle within 5 deg, or
the template itself when there is none (the only mode available without a query set).
"""

from __future__ import annotations

import numpy as np
import torch

from matcher.data.template_table import TemplateTable
from matcher.nets.image_input import DataError, fit, to_tensor
from matcher.search.query_rotation import rotate_images
from posekit.augment import augment
from posekit.geometry.pose_error import circular_diff_deg
from posekit.geometry.sphere import nearest_view
from template_bank import Bank


def template_table(banks: list[Bank]) -> TemplateTable:
    """The :class:`TemplateTable` of ``--templates`` banks (refuses any other kind of bank)."""
    for bank in banks:
        if bank.kind != "templates":
            raise DataError(f"{bank.path}: --templates needs template banks, this one holds "
                            f"{bank.kind}")
    return TemplateTable.build(banks)


def pair_queries(qbank: Bank, index: TemplateTable, rows: np.ndarray, max_deg: float,
                 self_bank: int | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Positive template (index into ``index``) for each query row in ``rows``.

    Returns (kept query rows, their positive template ids, counts). ``self_bank``: the template
    bank number that ``qbank`` is (self-pairs), so a template is not its own first choice.
    """
    q_obj = qbank.read("obj_id").astype(np.int64)[rows]
    q_dir = qbank.read("view_dir")[rows]
    q_inp = (qbank.read("inplane_deg").astype(np.float64)[rows]
             if "inplane_deg" in qbank.fields else np.zeros(len(rows)))
    positive = np.full(len(rows), -1, np.int64)
    no_object = no_positive = 0
    for obj in np.unique(q_obj):
        cand = np.flatnonzero(index.obj == obj)
        sel = np.flatnonzero(q_obj == obj)
        if not len(cand):
            no_object += len(sel)
            continue
        for i in sel:
            c = cand
            if q_inp[i] == 0 or self_bank is not None:
                same = c[circular_diff_deg(index.inplane_deg[c], q_inp[i]) < 1e-3]
                c = same if len(same) else c
            own = None
            if self_bank is not None:
                mine = (index.bank[c] == self_bank) & (index.row[c] == rows[i])
                own = c[mine]
                c = c[~mine]
            best = -1
            if len(c):
                j, ang = nearest_view(index.view_dir[c], q_dir[i])
                if ang[0] <= max_deg:
                    # Among templates of that view (all in-plane variants), nearest in-plane.
                    here = index.view_dir[c[j[0]]]
                    view = c[np.linalg.norm(index.view_dir[c] - here, axis=1) < 1e-6]
                    roll = circular_diff_deg(index.inplane_deg[view], q_inp[i])
                    best = int(view[np.argmin(roll)])
            if best < 0 and own is not None and len(own):
                best = int(own[0])
            if best < 0:
                no_positive += 1
            positive[i] = best
    keep = positive >= 0
    counts = {"queries": int(len(rows)), "no_object": int(no_object),
              "no_positive": int(no_positive), "pairs": int(keep.sum())}
    return rows[keep], positive[keep], counts


def read_template(index: TemplateTable, t: int, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Template ``t``'s image ``(3, S, S)`` float32 RGB in [0, 1] and mask ``(S, S)`` float32
    in {0, 1}, fitted to ``size``."""
    bank = index.banks[index.bank[t]]
    row = int(index.row[t])
    img = fit(to_tensor(bank.read("rgb", row)), size)
    mask = fit(torch.from_numpy(bank.read("mask", row).astype(np.float32))[None], size,
               "nearest")[0]
    return img, mask


def training_augment_params(augment_p: float, noise_std: float) -> dict:
    """``posekit.augment`` parameters of the training queries: each filter with probability
    ``augment_p``, blur radius up to 1.5 px, enhance factors in [0.5, 1.5] (stronger than the
    rendered scenes' defaults: the queries are augmented again at every epoch version), noise
    std drawn in [0, ``noise_std``] (``noise_std`` in [0, 1] image units)."""
    return {"p": float(augment_p), "blur_max_px": 1.5, "enhance": 0.5,
            "noise_max": 255.0 * float(noise_std), "jpeg_quality": []}


class PairDataset(torch.utils.data.Dataset):
    """(query image, template image, template mask, template id) per pair, and with ``hard``
    its hard negatives' images ``(k, 3, S, S)``, masks ``(k, S, S)`` and ids ``(k,)``
    (``training.hard_negatives``); banks opened lazily per worker."""

    def __init__(self, qbanks: list[Bank], pairs: np.ndarray, index: TemplateTable, size: int,
                 augment: bool = False, seed: int = 0, augment_p: float = 0.5,
                 noise_std: float = 0.02, augment_versions: int = 0,
                 align_inplane: bool = False, hard: np.ndarray | None = None):
        self.qbanks, self.pairs, self.index, self.size = qbanks, pairs, index, size
        self.hard = hard  # (P, k) template ids of each pair's hard negatives, or None
        self.align_inplane = align_inplane
        self.versions = int(augment_versions)  # > 0: epoch e augments as epoch e % versions
        self.augment, self.seed = augment, seed
        self.augment_params = training_augment_params(augment_p, noise_std)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self):
        return len(self.pairs)

    def __getitem__(self, i):
        qb, qrow, t = (int(v) for v in self.pairs[i])
        rgb = self.qbanks[qb].read("rgb", qrow)
        if self.augment:
            epoch = self.epoch % self.versions if self.versions else self.epoch
            rng = np.random.default_rng([self.seed, epoch, i])
            rgb = augment(rgb, rng, self.augment_params)
        q = fit(to_tensor(rgb), self.size)
        timg, tmask = self.template(t)
        if self.align_inplane:
            turn = self.residual_inplane(qb, qrow, t)
            if turn:
                timg = rotate_images(timg[None], turn)[0]
                tmask = (rotate_images(tmask[None, None], turn)[0, 0] > 0.5).float()
        if self.hard is None:
            return q, timg, tmask, t
        imgs, masks = zip(*(self.template(int(h)) for h in self.hard[i]), strict=True)
        return (q, timg, tmask, t, torch.stack(imgs), torch.stack(masks),
                torch.from_numpy(self.hard[i].copy()))

    def template(self, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        return read_template(self.index, t, self.size)

    def residual_inplane(self, qb: int, qrow: int, t: int) -> float:
        """Query minus template in-plane angle, deg in [-180, 180) (0 without the field)."""
        qbank = self.qbanks[qb]
        if "inplane_deg" not in qbank.fields:
            return 0.0
        d = float(qbank.read("inplane_deg", qrow)) - float(self.index.inplane_deg[t])
        return (d + 180.0) % 360.0 - 180.0


class TemplateDataset(torch.utils.data.Dataset):
    def __init__(self, index: TemplateTable, ids: np.ndarray, size: int):
        self.index, self.ids, self.size = index, ids, size

    def __len__(self):
        return len(self.ids)

    def __getitem__(self, i):
        return read_template(self.index, int(self.ids[i]), self.size)
