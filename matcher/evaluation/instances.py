"""Poses of ``matcher.predict`` scored per instance against a BOP folder's ground truth.

``gt_detections`` turns a scene's ``scene_gt_info.json`` boxes into BOP default detections (the
format ``matcher.predict --detections`` reads: what a detector gives, no pose; the ground-truth
pose rides along under ``gt_R`` / ``gt_t`` for scoring only). ``score_instances`` scores the
rank-0 pose of every detection: the paper's viewing-direction error (Acc15 is ``view_err_deg <
15``), the geodesic rotation error, the translation error (mm) and BOP's MSPD (px at 640 px
image width, ``bop_metrics.mspd``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def scene_K(folder: Path) -> dict[int, np.ndarray]:
    """Image id -> K (3, 3) of a BOP scene folder (``scene_camera.json``)."""
    cam = json.loads((Path(folder) / "scene_camera.json").read_text())
    return {int(k): np.array(v["cam_K"], dtype=float).reshape(3, 3) for k, v in cam.items()}


def gt_detections(folder: Path, images, obj_ids) -> list[dict]:
    """BOP default detections of the instances of ``obj_ids`` in ``images`` of one scene folder,
    from their visible boxes (``bbox_visib``; ``bbox_obj`` when absent), score 1."""
    folder = Path(folder)
    scene = int(folder.name)
    gt = json.loads((folder / "scene_gt.json").read_text())
    info = json.loads((folder / "scene_gt_info.json").read_text())
    dets = []
    for im in images:
        for g, i in zip(gt[str(im)], info[str(im)], strict=True):
            if g["obj_id"] in obj_ids:
                dets.append({"scene_id": scene, "image_id": int(im), "category_id": g["obj_id"],
                             "bbox": i.get("bbox_visib", i["bbox_obj"]), "score": 1.0,
                             "time": 0.0, "gt_R": g["cam_R_m2c"], "gt_t": g["cam_t_m2c"]})
    return dets


def score_instances(poses: list[dict], dets: list[dict], symmetry: dict, models: dict,
                    K: dict) -> list[dict]:
    """One row per rank-0 pose of ``poses`` (``matcher.predict``'s ``poses.json``), matched to
    its detection. ``symmetry``: obj id -> the bank's symmetry tag (viewing-direction error);
    ``models``: obj id -> (vertices mm, faces, models_info entry) (``refined.load_models``);
    ``K``: (scene id, image id) -> (3, 3)."""
    from matcher.evaluation.bop_metrics import bop_symmetries, mspd
    from posekit.geometry.pose_error import geodesic_deg, viewpoint_error_deg

    rows = []
    for p in (p for p in poses if p["rank"] == 0):
        d = next(d for d in dets if (d["scene_id"], d["image_id"], d["category_id"]) ==
                 (p["scene_id"], p["im_id"], p["det_obj_id"]))
        R, t = np.array(p["R_m2c"]), np.array(p["t_m2c_mm"])
        R_gt, t_gt = np.array(d["gt_R"]).reshape(3, 3), np.array(d["gt_t"])
        obj = d["category_id"]
        rows.append({"scene_id": p["scene_id"], "im_id": p["im_id"], "obj_id": obj,
                     "found_obj": p["obj_id"], "score": p["score"],
                     "view_err_deg": float(viewpoint_error_deg(R, t, R_gt, t_gt,
                                                               symmetry.get(obj))),
                     "rot_err_deg": float(geodesic_deg(R, R_gt)),
                     "t_err_mm": float(np.linalg.norm(t - t_gt)), "depth_gt_mm": float(t_gt[2]),
                     "mspd_px": float(mspd(R, t, R_gt, t_gt, K[(p["scene_id"], p["im_id"])],
                                           models[obj][0], bop_symmetries(models[obj][2])))})
    return rows
