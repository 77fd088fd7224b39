"""The paper's metrics per query and their summaries (Sec. 4.1).

* pose error: the angle (deg) between the predicted and ground-truth viewing directions on the
  sphere, in-plane rotation removed, minimised over the GT object's symmetries
  (``posekit.geometry.pose_error.view_error_sym_deg``: closed form for continuous symmetries);
* Acc15: pose error < 15 deg AND the retrieved template's object is the query's object;
* recognition: the retrieved object is the query's object;
* for T-LESS, VSD recall (``matcher.evaluation.vsd``) with the predicted translation.

``summarize`` returns the JSON-ready dictionary written to ``metrics.json``: overall numbers and
the same numbers per object (keys are object ids as strings).

Failures are failures: a query without a prediction (no template of its object to search under
the known-object protocol, no translation, no VSD error) has a NaN error and counts as a miss
in every rate (Acc15, recognition, VSD recall); the number of such queries is reported as
``failures`` (and ``vsd_failures``). Every rate comes with its binomial standard error
``*_se = sqrt(p (1 - p) / n)`` over the ``queries`` it was computed on: on 120 queries at 25 %
that is about 4 points, so smaller differences are noise.
"""

from __future__ import annotations

import numpy as np

from matcher.evaluation.vsd import vsd_recall
from posekit.geometry.pose_error import view_error_sym_deg

ACC_DEG = 15.0  # Acc15: the paper's threshold on the viewing-direction error (deg)
VSD_TAU = 0.3  # VSD recall: error below this counts as correct (BOP, the paper's T-LESS metric)


def binomial_se(p: float, n: int) -> float:
    """Standard error of a rate ``p`` measured on ``n`` independent queries."""
    return float(np.sqrt(p * (1.0 - p) / n)) if n else float("nan")


def query_errors(pred_obj, pred_dir, gt_obj, gt_dir, symmetry: dict) -> dict:
    """Per-query arrays: ``obj_ok`` bool, ``pose_error_deg`` float, ``acc15`` bool.

    ``pred_obj``/``gt_obj`` (Q,) object ids; ``pred_dir``/``gt_dir`` (Q, 3) unit viewing
    directions; ``symmetry``: object id -> BOP symmetry dict (``{}``/absent: none)."""
    pred_obj, gt_obj = np.asarray(pred_obj, np.int64), np.asarray(gt_obj, np.int64)
    pred_dir, gt_dir = np.asarray(pred_dir, np.float64), np.asarray(gt_dir, np.float64)
    if pred_dir.shape != gt_dir.shape or pred_dir.shape != (len(gt_obj), 3):
        raise ValueError(f"viewing directions {pred_dir.shape} / {gt_dir.shape} for "
                         f"{len(gt_obj)} queries")
    err = np.full(len(gt_obj), np.nan)
    # a query without a prediction (pred_obj < 0 or a NaN direction) keeps a NaN error: a miss
    has = (pred_obj >= 0) & np.isfinite(pred_dir).all(1)
    for obj in np.unique(gt_obj):
        sel = (gt_obj == obj) & has
        if sel.any():
            err[sel] = view_error_sym_deg(pred_dir[sel], gt_dir[sel], symmetry.get(int(obj)))
    obj_ok = (pred_obj == gt_obj) & has
    with np.errstate(invalid="ignore"):  # NaN < 15 is False: a failure is no hit
        acc = obj_ok & (err < ACC_DEG)
    return {"obj_ok": obj_ok, "pose_error_deg": err, "acc15": acc}


def _numbers(e: dict, sel: np.ndarray) -> dict:
    n = int(sel.sum())
    if not n:
        return {"queries": 0}
    err = e["pose_error_deg"][sel]
    ok = e["obj_ok"][sel]
    fin = np.isfinite(err)
    acc, rec = float(e["acc15"][sel].mean()), float(ok.mean())
    out = {"queries": n, "failures": int((~fin).sum()),
           "acc15": acc, "acc15_se": binomial_se(acc, n),
           "recognition": rec, "recognition_se": binomial_se(rec, n),
           # pose errors: over the queries that have a prediction (failures are in the rates)
           "mean_pose_error_deg": float(err[fin].mean()) if fin.any() else None,
           "median_pose_error_deg": float(np.median(err[fin])) if fin.any() else None,
           "mean_pose_error_deg_correct_object": float(err[ok].mean()) if ok.any() else None}
    if "vsd_error" in e:
        v = e["vsd_error"][sel]
        recall = vsd_recall(v, VSD_TAU)  # a NaN error (no estimate) is a miss
        out.update(vsd_recall=recall, vsd_recall_se=binomial_se(recall, n),
                   vsd_failures=int((~np.isfinite(v)).sum()))
    return out


def summarize(errors: dict, gt_obj) -> dict:
    """Overall and per-object numbers: ``acc15``, ``mean_pose_error_deg``, ``recognition``
    (``{"overall": x, "per_object": {id: x}}``), ``per_object`` (all numbers per object)."""
    gt_obj = np.asarray(gt_obj, np.int64)
    overall = _numbers(errors, np.ones(len(gt_obj), bool))
    per_object = {str(int(o)): _numbers(errors, gt_obj == o) for o in np.unique(gt_obj)}
    out = dict(overall)
    out["recognition"] = {"overall": overall.get("recognition"),
                          "per_object": {k: v["recognition"] for k, v in per_object.items()}}
    out["per_object"] = per_object
    return out
