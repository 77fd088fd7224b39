"""``matcher.eval --refine`` and the BOP pose scores of ``--models``: the refined predictions of
a query set (``matcher.refine``), and per-query MSSD / MSPD with the average recalls
(``matcher.evaluation.bop_metrics``) for the coarse and the refined poses alike.

A refined prediction starts from the same search as the coarse one (the first variant: Sim*
with M and O at the run's delta): the best ``top_k`` templates of the query (under its chosen
query rotation), each with the projective translation of the query's mask box, are refined;
the winner's object is the prediction's object, and its pose gives the viewing direction that
Acc15 is measured on. Rotation errors (``rotation_error_deg``: geodesic, symmetry-aware) and
translation errors (``translation_error_mm``) are reported for both poses, as medians over the
queries whose object was recognised.
"""

from __future__ import annotations

import time

import numpy as np

from matcher.engine.pose import bbox_of_mask, projective_translation
from matcher.evaluation.bop_metrics import (
    VSD_DELTA_MM,
    VSD_TAUS,
    average_recalls,
    bop_symmetries,
    mspd,
    mssd,
)
from matcher.evaluation.metrics import query_errors
from matcher.evaluation.vsd import pose_vsd_taus
from matcher.search.query_rotation import unrotate
from posekit.geometry.pose_error import rotation_error_sym_deg, view_dir_from_pose


def _hypotheses(ev, qbank, r: int, rows_k: np.ndarray, rot_deg: float, bb_q) -> list:
    t = ev.templates
    K_q = qbank.read("K", int(r))
    out = []
    for b in rows_k:
        b = int(b)
        if b < 0:
            continue
        R = unrotate(t.R_m2c[b], t.t_m2c[b], rot_deg)[0]
        t0 = None if bb_q is None else projective_translation(
            t.t_m2c[b], t.K[b], bbox_of_mask(t.image(b, "mask")), K_q, bb_q)
        out.append((b, R, t0))
    return out


def _topk_rows(ev, f, q_obj, k: int, variant, group: str, known_object: bool) -> np.ndarray:
    """(N, k) template rows of the best k per query: over the searched group, or (known
    object) within the query's own object, -1 where there are fewer."""
    if not known_object:
        return ev.index.topk(f, k, rows=ev.group_rows(q_obj, group), plan=ev.plan,
                             scoring=variant.scoring).rows
    out = np.full((len(f), k), -1, np.int64)
    have = set(ev.templates.obj.tolist())
    for obj in np.unique(q_obj):
        sel = np.flatnonzero(q_obj == obj)
        if int(obj) in have:
            r = ev.index.topk(f[sel], k, rows=ev.index.rows_of([obj]), plan=ev.plan,
                              scoring=variant.scoring).rows
            out[sel, :r.shape[1]] = r
    return out


def refine_predictions(ev, refiner, qbank, rows, feats, pred: dict, variant,
                       group: str = "queries", known_object: bool = False) -> dict:
    """The refined twin of ``pred`` (``Evaluation.run``'s output for ``variant``): same keys,
    refined ``pred_R_m2c`` / ``pred_t_m2c`` / ``pred_obj`` / errors, plus ``refine_inliers``,
    ``refine_fallback`` and ``refine_ms``."""
    k = refiner.cfg["top_k"]
    q_obj = pred["obj_id"]
    n = len(rows)
    f = feats if feats.ndim == 4 else feats[np.arange(n), pred["rotation_index"]]
    best_rows = _topk_rows(ev, f, q_obj, k, variant, group, known_object)
    t = ev.templates
    R_out = np.full((n, 3, 3), np.nan)
    t_out = np.full((n, 3), np.nan)
    obj_out = np.full(n, -1, np.int64)
    inliers, fallback, ms = np.zeros(n, np.int64), np.zeros(n, bool), np.zeros(n)
    for i, r in enumerate(rows):
        start = time.perf_counter()
        try:
            bb_q = bbox_of_mask(qbank.read("mask", int(r)))
        except ValueError:
            bb_q = None
        hyps = _hypotheses(ev, qbank, int(r), best_rows[i],
                           float(pred["query_rotation_deg"][i]), bb_q)
        if not hyps:
            continue
        res = refiner.refine(qbank.read("rgb", int(r)), qbank.read("K", int(r)), hyps)
        R_out[i], t_out[i], obj_out[i] = res.R_m2c, res.t_m2c, t.obj[res.row]
        inliers[i], fallback[i] = res.inliers, res.fallback
        ms[i] = 1000 * (time.perf_counter() - start)
    pred_dir = np.full((n, 3), np.nan)
    ok = np.isfinite(t_out).all(1)
    if ok.any():
        pred_dir[ok] = view_dir_from_pose(R_out[ok], t_out[ok])
    e = query_errors(obj_out, pred_dir, q_obj, qbank.read("view_dir")[rows], t.symmetry)
    out = {**pred, **e, "pred_obj": obj_out, "pred_R_m2c": R_out, "pred_t_m2c": t_out,
           "refine_inliers": inliers, "refine_fallback": fallback, "refine_ms": ms}
    return out


def pose_errors(pred: dict, qbank, rows, symmetry: dict) -> dict:
    """Per query: symmetry-aware geodesic rotation error (deg) and translation error (mm) of
    the predicted pose; NaN without a prediction."""
    n = len(rows)
    rot, trans = np.full(n, np.nan), np.full(n, np.nan)
    R_gt, t_gt = qbank.read("R_m2c")[rows], qbank.read("t_m2c")[rows]
    for i in range(n):
        R, tt = pred["pred_R_m2c"][i], pred["pred_t_m2c"][i]
        if np.isfinite(R).all():
            rot[i] = float(rotation_error_sym_deg(R, R_gt[i], symmetry.get(int(
                pred["obj_id"][i]))))
        if np.isfinite(tt).all():
            trans[i] = float(np.linalg.norm(tt - t_gt[i]))
    return {"rotation_error_deg": rot, "translation_error_mm": trans}


def bop_errors(pred: dict, qbank, rows, models: dict) -> dict:
    """Per query: MSSD (mm) and MSPD (px) of the predicted pose against the ground truth,
    NaN when the predicted object is wrong or there is no pose (BOP scores a pose of the
    query's object; a wrong object is a miss). ``models``: obj id -> (points (N, 3) mm,
    models_info entry)."""
    n = len(rows)
    e_sd, e_pd = np.full(n, np.nan), np.full(n, np.nan)
    with_vsd = "depth" in qbank.fields and _scene_depth(qbank)
    e_vsd = np.full((n, len(VSD_TAUS)), np.nan)
    syms = {}
    for i, r in enumerate(rows):
        obj = int(pred["obj_id"][i])
        R, t = pred["pred_R_m2c"][i], pred["pred_t_m2c"][i]
        if int(pred["pred_obj"][i]) != obj or not (np.isfinite(R).all() and
                                                  np.isfinite(t).all()):
            continue
        pts, faces, info = models[obj]
        if obj not in syms:
            syms[obj] = bop_symmetries(info)
        row = qbank.row(int(r))
        e_sd[i] = mssd(R, t, row["R_m2c"], row["t_m2c"], pts, syms[obj])
        e_pd[i] = mspd(R, t, row["R_m2c"], row["t_m2c"], row["K"], pts, syms[obj])
        if with_vsd:
            e_vsd[i] = pose_vsd_taus(pts, faces, row["K"], R, t, row["R_m2c"], row["t_m2c"],
                                     qbank.read("depth_mm", int(r)), row["mask"].shape,
                                     np.asarray(VSD_TAUS) * float(info["diameter"]),
                                     VSD_DELTA_MM)
    out = {"mssd_mm": e_sd, "mspd_px": e_pd}
    if with_vsd:
        out["vsd_errors_taus"] = e_vsd
    return out


def _scene_depth(qbank) -> bool:
    """True when the query set's depth shows the scene (real frames, or synthetic scenes that
    stored it: ``queries.depth = "scene"``), as VSD's visibility test needs."""
    cfg = qbank.config if isinstance(qbank.config, dict) else {}
    return cfg.get("mode") != "queries" or (cfg.get("queries") or {}).get("depth") == "scene"


def pose_summary(pred: dict, qbank, rows, models: dict | None) -> dict:
    """Medians of the rotation / translation errors over recognised queries, and (with
    ``models``) AR_MSSD, AR_MSPD (and AR_VSD and AR when ``pred`` has ``vsd_errors_taus``: a
    query set whose depth shows the scene)."""
    ok = pred["obj_ok"]
    out = {}
    for key in ("rotation_error_deg", "translation_error_mm"):
        v = pred[key][ok & np.isfinite(pred[key])]
        out[f"median_{key}"] = float(np.median(v)) if len(v) else float("nan")
    if models is not None:
        diam = np.array([float(models[int(o)][2]["diameter"]) for o in pred["obj_id"]])
        width = np.array([qbank.read("rgb", int(r)).shape[1] for r in rows[:1]] * len(rows))
        out.update(average_recalls(pred["mssd_mm"], pred["mspd_px"], diam, width,
                                   pred.get("vsd_errors_taus")))
    if "refine_fallback" in pred:
        out["refine_fallbacks"] = int(pred["refine_fallback"].sum())
        ms = pred["refine_ms"][pred["refine_ms"] > 0]
        out["refine_ms_per_query"] = float(np.median(ms)) if len(ms) else float("nan")
    return out


def load_models(models_dir, obj_ids, info: dict | None = None) -> dict:
    """obj id -> (vertices (N, 3) mm, faces (F, 3), models_info-style entry) from a BOP models
    folder; the
    entries (``diameter`` and the symmetry keys) from ``info`` when given (e.g. the banks'
    objects tables), else from the folder's ``models_info.json``."""
    from pathlib import Path

    from matcher.data.bop import model_path
    from posekit.bop.io import read_models_info, read_ply

    where = Path(models_dir) / "models_info.json"
    info = read_models_info(where) if info is None else info
    out = {}
    for obj in obj_ids:
        obj = int(obj)
        if obj not in info:
            raise ValueError(f"{where}: no object {obj}")
        mesh = read_ply(model_path(Path(models_dir), obj))
        out[obj] = (mesh.vertices_mm, mesh.faces, info[obj])
    return out
