"""The paper's metrics per query and their summaries (Sec. 4.1; FACTS "Search and evaluation").

* pose error: the angle (deg) between the predicted and ground-truth viewing directions on the
  sphere, in-plane rotation removed, minimised over the GT object's symmetries
  (``template_bank.pose_error.view_error_sym_deg``: closed form for continuous symmetries);
* Acc15: pose error < 15 deg AND the retrieved template's object is the query's object;
* recognition: the retrieved object is the query's object;
* for T-LESS, VSD recall (``matcher.vsd``) with the predicted translation.

``summarize`` returns the JSON-ready dictionary written to ``metrics.json``: overall numbers and
the same numbers per object (keys are object ids as strings).
"""

from __future__ import annotations

import numpy as np

from template_bank.pose_error import view_error_sym_deg

ACC_DEG = 15.0


def query_errors(pred_obj, pred_dir, gt_obj, gt_dir, symmetry: dict) -> dict:
    """Per-query arrays: ``obj_ok`` bool, ``pose_error_deg`` float, ``acc15`` bool.

    ``pred_obj``/``gt_obj`` (Q,) object ids; ``pred_dir``/``gt_dir`` (Q, 3) unit viewing
    directions; ``symmetry``: object id -> BOP symmetry dict (``{}``/absent: none)."""
    pred_obj, gt_obj = np.asarray(pred_obj, np.int64), np.asarray(gt_obj, np.int64)
    pred_dir, gt_dir = np.asarray(pred_dir, np.float64), np.asarray(gt_dir, np.float64)
    if pred_dir.shape != gt_dir.shape or pred_dir.shape != (len(gt_obj), 3):
        raise ValueError(f"viewing directions {pred_dir.shape} / {gt_dir.shape} for "
                         f"{len(gt_obj)} queries")
    err = np.empty(len(gt_obj))
    for obj in np.unique(gt_obj):
        sel = gt_obj == obj
        err[sel] = view_error_sym_deg(pred_dir[sel], gt_dir[sel], symmetry.get(int(obj)))
    obj_ok = pred_obj == gt_obj
    return {"obj_ok": obj_ok, "pose_error_deg": err, "acc15": obj_ok & (err < ACC_DEG)}


def _numbers(e: dict, sel: np.ndarray) -> dict:
    n = int(sel.sum())
    if not n:
        return {"queries": 0}
    err = e["pose_error_deg"][sel]
    ok = e["obj_ok"][sel]
    out = {"queries": n,
           "acc15": float(e["acc15"][sel].mean()),
           "recognition": float(ok.mean()),
           "mean_pose_error_deg": float(err.mean()),
           "median_pose_error_deg": float(np.median(err)),
           "mean_pose_error_deg_correct_object": float(err[ok].mean()) if ok.any() else None}
    if "vsd_error" in e:
        v = e["vsd_error"][sel]
        v = v[np.isfinite(v)]
        out["vsd_recall"] = float((v < 0.3).mean()) if len(v) else None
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
