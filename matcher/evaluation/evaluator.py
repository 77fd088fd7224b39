"""Evaluation core: features of banks and queries, search, poses, per-query errors.

``Evaluation`` is the inference engine (``matcher.engine.engine.Engine``: one checkpoint, the
``/features`` of one or more template banks, the search index) with query sets on top:
``run(query_bank, variant)`` retrieves the best template of every query and returns per-query
predictions and errors. Used by ``python -m matcher.eval`` (``matcher.evaluation.evaluate``),
which writes the reports.

Search protocol (paper Sec. 4): over the templates of all objects of the test group, so
recognition is part of the task; the group is, by default, the objects of the query set (a
protocol's test set holds every object of its group), or every object of the banks
(``group="banks"``), or ``objects``; ``known_object=True`` restricts the
search to the query's own object (the T-LESS protocol of the paper). Rotation = the retrieved
template's ``R_m2c``; translation by projective distance (``matcher.engine.pose``) from the
query's ground-truth box (its full mask, as the paper's GT-box protocol) and the template's mask
box. ``query_rotations``: the query is also searched rotated by these in-plane angles
(``matcher.search.query_rotation``, a deviation from the paper); the best-scoring rotation wins
and its template's pose is turned back into the query's crop.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from matcher.engine.engine import Engine
from matcher.engine.pose import bbox_of_mask, projective_translation
from matcher.evaluation.metrics import query_errors
from matcher.nets.image_input import fit, to_tensor
from matcher.nets.inference import forward_batch
from matcher.search.query_rotation import best_rotation, rotate_images, unrotate
from matcher.search.scoring import SIM_STAR, Scoring
from template_bank import Bank, BankError

__all__ = ["EvalError", "Evaluation", "Variant", "ablation_variants", "label_of",
           "open_query_bank"]


class EvalError(ValueError):
    pass


@dataclass(frozen=True)
class Variant:
    """A named scoring: the paper's Sim* (default) and its ablations."""

    name: str = "Sim* (M, O)"
    scoring: Scoring = SIM_STAR


def ablation_variants(base: Scoring, deltas=(0.0, 0.1, 0.3, 0.4)) -> list[Variant]:
    """The paper's ablations of ``base`` (the run's scoring): Sim* itself, without O (Sim,
    Eq. 4), without M, without both (all at ``base.delta``), and a delta sweep of Sim* (the
    values of ``deltas`` other than ``base.delta``)."""
    out = [Variant(scoring=base),
           Variant("no O (Sim)", base.replace(use_occlusion=False)),
           Variant("no M", base.replace(use_mask=False)),
           Variant("no M, no O", base.replace(use_mask=False, use_occlusion=False))]
    out += [Variant(f"delta={d:g}", base.replace(delta=float(d)))
            for d in deltas if abs(d - base.delta) > 1e-9]
    return out


class Evaluation(Engine):
    def __init__(self, checkpoint, bank_paths, *, batch: int | None = None, **options):
        """The engine (``matcher.engine.engine.Engine``: ``options`` are its keywords) over
        the template banks, and query sets searched ``batch`` crops per forward (default
        ``matcher.nets.inference.forward_batch``). ``objects`` (one of ``options``) is the
        test group: queries and searched templates are those objects only."""
        super().__init__(checkpoint, bank_paths, **options)
        self.progress = options.get("progress", True)
        self.batch = batch or forward_batch(self.checkpoint.input_size, self.device)

    # ------------------------------------------------------------------ queries
    @torch.no_grad()
    def query_features(self, qbank: Bank, rows: np.ndarray) -> np.ndarray:
        """Float32 features of the query crops: ``(N, C, H, W)``, or ``(N, V, C, H, W)`` with V
        query rotations (``query_rotations`` of more than one angle)."""
        from tqdm import tqdm

        size, out = self.model.input_size, []
        for s in tqdm(range(0, len(rows), self.batch), desc=f"queries {qbank.path.name}",
                      disable=not self.progress):
            imgs = torch.stack([fit(to_tensor(qbank.read("rgb", int(r))), size)
                                for r in rows[s:s + self.batch]])
            imgs = imgs.to(self.device)
            per = [self.model(rotate_images(imgs, a)).float().cpu().numpy()
                   for a in self.rotations]
            out.append(per[0] if len(per) == 1 else np.stack(per, axis=1))
        return np.concatenate(out) if out else np.zeros((0,))

    def select_queries(self, qbank: Bank, objects=None) -> tuple[np.ndarray, dict]:
        """Query rows to evaluate: every query of the file (of ``objects`` when given).

        A query whose object has no template in the banks is evaluated all the same and is a
        miss (the all-objects search retrieves another object; the known-object search has
        nothing to retrieve): counted in ``counts["no_templates"]`` and warned about, never
        dropped from the denominator. ``--objects`` is the way to evaluate a subset."""
        if qbank.kind != "queries":
            raise EvalError(f"{qbank.path}: holds {qbank.kind}; --queries needs a query set")
        q_obj = qbank.read("obj_id").astype(np.int64)
        have = set(self.templates.obj.tolist())
        want = set(q_obj.tolist()) if objects is None else {int(o) for o in objects}
        if not want & have:
            raise EvalError(f"{qbank.path}: no object in common with the template banks (queries"
                            f": {sorted(set(q_obj.tolist()))}, templates: {sorted(have)}"
                            + (f", requested {sorted(objects)}" if objects else "") + ")")
        rows = np.flatnonzero(np.isin(q_obj, sorted(want)))
        if not len(rows):
            raise EvalError(f"{qbank.path}: no query of the requested objects {sorted(want)} "
                            f"(queries: {sorted(set(q_obj.tolist()))})")
        missing = sorted(set(q_obj[rows].tolist()) - have)
        n_missing = int(np.isin(q_obj[rows], missing).sum())
        if missing:
            print(f"warning: {qbank.path}: {n_missing} queries of objects {missing} have no "
                  f"template in the banks; they count as misses (restrict with --objects)",
                  file=sys.stderr)
        return rows, {"queries_in_file": int(len(q_obj)), "evaluated": int(len(rows)),
                      "no_templates": n_missing, "objects_without_templates": missing}

    def group_rows(self, q_obj: np.ndarray, group: str):
        """Templates searched for a query set: ``--objects`` when given, else the objects of the
        query set (``group="queries"``: the protocol's test group) or of the banks."""
        if self.search_rows is not None:
            return self.search_rows
        if group == "banks":
            return None
        if group != "queries":
            raise EvalError(f"--group must be 'queries' or 'banks', not {group!r}")
        have = set(self.templates.obj.tolist())
        return self.index.rows_of(sorted(set(q_obj.tolist()) & have))

    def searched_objects(self, q_obj: np.ndarray, known_object: bool,
                         group: str = "queries") -> list[int]:
        """Objects whose templates a query set is searched over (reported with every set)."""
        if known_object:
            return sorted(set(q_obj.tolist()) & set(self.templates.obj.tolist()))
        rows = self.group_rows(q_obj, group)
        objs = self.templates.obj if rows is None else self.templates.obj[rows]
        return sorted(set(objs.tolist()))

    def search(self, feats, q_obj, variant: Variant, known_object: bool, group: str = "queries"):
        """(best template row, its score, index of the query rotation) per query; row -1 and a
        NaN score where there is nothing to retrieve."""
        if feats.ndim == 5:  # (N, V, ...): search every rotation, keep the best-scoring one
            n, v = feats.shape[:2]
            best, score, _ = self.search(feats.reshape(n * v, *feats.shape[2:]),
                                         np.repeat(q_obj, v), variant, known_object, group)
            best, score = best.reshape(n, v), score.reshape(n, v)
            pick = best_rotation(score)
            at = np.arange(n)
            return best[at, pick], score[at, pick], pick
        zero = np.zeros(len(feats), np.int64)
        if not known_object:
            hits = self.index.topk(feats, 1, rows=self.group_rows(q_obj, group),
                                   plan=self.plan, scoring=variant.scoring)
            return hits.rows[:, 0], hits.scores[:, 0], zero
        # known object: within the query's own object; without a template of it, no prediction
        best = np.full(len(feats), -1, np.int64)
        score = np.full(len(feats), np.nan, np.float32)
        have = set(self.templates.obj.tolist())
        for obj in np.unique(q_obj):
            if int(obj) not in have:
                continue
            sel = np.flatnonzero(q_obj == obj)
            hits = self.index.topk(feats[sel], 1, rows=self.index.rows_of([obj]),
                                   plan=self.plan, scoring=variant.scoring)
            best[sel], score[sel] = hits.rows[:, 0], hits.scores[:, 0]
        return best, score, zero

    def translations(self, qbank: Bank, rows: np.ndarray, best: np.ndarray) -> np.ndarray:
        t = self.templates
        out = np.full((len(rows), 3), np.nan)
        for i, (r, b) in enumerate(zip(rows, best, strict=True)):
            if b < 0:  # no prediction
                continue
            try:
                bb_q = bbox_of_mask(qbank.read("mask", int(r)))
                bb_t = bbox_of_mask(t.image(int(b), "mask"))
            except ValueError:
                continue
            out[i] = projective_translation(t.t_m2c[b], t.K[b], bb_t, qbank.read("K", int(r)),
                                            bb_q)
        return out

    def run(self, qbank: Bank, rows: np.ndarray, feats: np.ndarray, variant: Variant,
            known_object: bool = False, with_translation: bool = True,
            group: str = "queries") -> dict:
        """Per-query predictions and errors of one variant (arrays, aligned with ``rows``)."""
        q_obj = qbank.read("obj_id").astype(np.int64)[rows]
        best, score, rot = self.search(feats, q_obj, variant, known_object, group)
        rot_deg = np.asarray(self.rotations, np.float64)[rot]
        t = self.templates
        has = best >= 0  # -1: nothing to retrieve (known object without templates)
        b = np.where(has, best, 0)
        pred_obj = np.where(has, t.obj[b], -1)
        pred_dir = np.where(has[:, None], t.view_dir[b], np.nan)
        e = query_errors(pred_obj, pred_dir, q_obj, qbank.read("view_dir")[rows], t.symmetry)
        out = {"row": rows, "obj_id": q_obj, "pred_template": best, "score": score,
               "pred_obj": pred_obj, "rotation_index": rot, "query_rotation_deg": rot_deg, **e}
        if with_translation:
            # the translation comes from the unrotated query's box; the rotation is the
            # template's, turned back by the query rotation it was matched under
            out["pred_t_m2c"] = self.translations(qbank, rows, best)
            R = unrotate(t.R_m2c[b], t.t_m2c[b], rot_deg)[0]
            out["pred_R_m2c"] = np.where(has[:, None, None], R, np.nan)
        return out

    def gt_template(self, view_dir: np.ndarray, obj: int, R_m2c: np.ndarray | None = None) -> int:
        """The template of ``obj`` nearest to the ground truth: by rotation (geodesic, so the
        in-plane variant matches too) when the object has in-plane variants and ``R_m2c`` is
        given, else by viewing direction (LINEMOD-style banks: in-plane removed)."""
        rows = np.flatnonzero(self.templates.obj == obj)
        variants = len(np.unique(self.templates.inplane_deg[rows])) > 1
        if R_m2c is not None and variants:  # max trace(R_t^T R) = min geodesic angle
            return int(rows[np.argmax(np.einsum("nij,ij->n", self.templates.R_m2c[rows],
                                                np.asarray(R_m2c)))])
        return int(rows[np.argmax(self.templates.view_dir[rows] @ view_dir)])


def open_query_bank(path) -> Bank:
    try:
        return Bank(path)
    except (OSError, BankError) as err:
        raise EvalError(f"cannot read query set {path}: {err}") from err


def label_of(path) -> str:
    return Path(path).stem
