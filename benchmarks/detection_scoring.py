"""Scores of 2D detections against BOP ground truth (used by ``benchmarks/detection.py``).

A row is one image: ``gts`` ``[[obj_id, bbox_obj, bbox_visib, visib_fract], ...]`` and
``detections`` ``[{"obj_id", "bbox", "score", ...}, ...]`` best first, boxes ``(x, y, w, h)`` px.
Two ground-truth boxes are scored, each on its own:

- ``bbox_obj``, the whole object ("amodal"): BOP's default for its 2D detection task
  (bop_toolkit's ``calc_gt_coco`` with ``bbox_type="amodal"``), and what a template's box is;
- ``bbox_visib``, its visible part ("modal").

Ground truths under ``min_visib`` are neither counted nor held against a detection that finds
them (BOP's ignored instances).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from matcher.detection.boxes import iou_matrix

BOX_KINDS = {"bbox_obj": 1, "bbox_visib": 2}  # ground-truth box -> its column in a gts row


def average_precision(scores, tp, n_pos: int) -> float:
    """All-point interpolated AP of detections (``scores``, ``tp`` 0/1) against ``n_pos``."""
    if n_pos == 0:
        return float("nan")
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    hits = np.asarray(tp, np.float64)[order]
    ctp, cfp = np.cumsum(hits), np.cumsum(1 - hits)
    rec = np.concatenate([[0.0], ctp / n_pos, [1.0]])
    prec = np.concatenate([[0.0], ctp / np.maximum(ctp + cfp, 1e-12), [0.0]])
    prec = np.maximum.accumulate(prec[::-1])[::-1]
    step = np.nonzero(rec[1:] != rec[:-1])[0]
    return float(np.sum((rec[step + 1] - rec[step]) * prec[step + 1]))


def match(dets: list[dict], gts: list[list], min_visib: float, box: str):
    """Per detection: 1 true positive, 0 false positive, -1 ignored (an under-visible GT);
    per counted GT index: the rank, within its object, of the detection that found it."""
    col = BOX_KINDS[box]
    flags, gt_rank = [], {}
    by_obj = defaultdict(list)
    for d in dets:
        by_obj[d["obj_id"]].append(d)
    for obj, found in by_obj.items():
        boxes = [(k, g) for k, g in enumerate(gts) if g[0] == obj]
        taken = set()
        for rank, d in enumerate(found):  # best first
            ious = iou_matrix([d["bbox"]], [g[col] for _, g in boxes])[0] \
                if boxes else np.zeros(0)
            flag = 0
            for j in np.argsort(-ious):
                k, g = boxes[j]
                if ious[j] < 0.5 or k in taken:
                    continue
                taken.add(k)
                flag = 1 if g[3] >= min_visib else -1
                if flag == 1:
                    gt_rank[k] = rank
                break
            flags.append((d, flag))
    return flags, gt_rank


def score(rows: list[dict], min_visib: float, box: str) -> dict:
    """Per object and in total: top-1 and any-kept recall at IoU 0.5, AP50, false positives
    per image, against ``box`` (``BOX_KINDS``)."""
    per = defaultdict(lambda: {"scores": [], "tp": [], "n_pos": 0, "top1": 0, "any": 0,
                               "fp": 0, "images": 0})
    for row in rows:
        gts = row["gts"]
        flags, gt_rank = match(row["detections"], gts, min_visib, box)
        for o in sorted({g[0] for g in gts}):
            per[o]["images"] += 1
            per[o]["n_pos"] += sum(1 for g in gts if g[0] == o and g[3] >= min_visib)
        for k, rank in gt_rank.items():
            per[gts[k][0]]["any"] += 1
            per[gts[k][0]]["top1"] += rank == 0
        for d, flag in flags:
            if flag >= 0:
                s = per[d["obj_id"]]
                s["scores"].append(d["score"])
                s["tp"].append(flag)
                s["fp"] += flag == 0
    objs = {}
    for o, s in sorted(per.items()):
        n = max(s["n_pos"], 1)
        objs[o] = {"ground_truths": s["n_pos"], "images": s["images"],
                   "recall_top1": s["top1"] / n, "recall_any": s["any"] / n,
                   "ap50": average_precision(s["scores"], s["tp"], s["n_pos"]),
                   "fp_per_image": s["fp"] / max(s["images"], 1)}
    n_pos = sum(s["n_pos"] for s in per.values())
    total = {"ground_truths": n_pos,
             "recall_top1": sum(s["top1"] for s in per.values()) / max(n_pos, 1),
             "recall_any": sum(s["any"] for s in per.values()) / max(n_pos, 1),
             "mean_ap50": float(np.nanmean([v["ap50"] for v in objs.values()])) if objs else 0,
             "fp_per_image": sum(s["fp"] for s in per.values()) / max(len(rows), 1),
             "images": len(rows)}
    return {"total": total, "objects": objs}


def pose_summary(rows: list[dict]) -> dict:
    """End-to-end Acc15 of every pose column the rows hold (view errors in deg, None: none)."""
    poses = [p for r in rows for p in r.get("poses", [])]
    if not poses:
        return {}
    n = len(poses)
    keys = [k for k in poses[0] if k != "obj_id"]
    return {"instances": n, **{f"acc15_{k}": sum(1 for p in poses if p.get(k) is not None
                                                 and p[k] < 15) / n for k in keys}}


def markdown(res: dict) -> str:
    lines = []
    for box, sc in res["scores"].items():
        t = sc["total"]
        se = np.sqrt(t["recall_top1"] * (1 - t["recall_top1"]) / max(t["ground_truths"], 1))
        lines += [f"Detection against `{box}`, {t['images']} images, {t['ground_truths']} ground "
                  f"truths with visibility >= {res['min_visib']}: top-1 recall@0.5 "
                  f"{100 * t['recall_top1']:.1f} +- {100 * se:.1f} %, any-kept recall "
                  f"{100 * t['recall_any']:.1f} %, mean AP50 {t['mean_ap50']:.3f}, "
                  f"{t['fp_per_image']:.2f} false positives per image", ""]
    lines += [f"Median time per image: {res['median_time_s']:.2f} s", ""]
    if res["poses"]:
        p = res["poses"]
        parts = ", ".join(f"{k[6:]} {100 * v:.1f} %" for k, v in p.items() if k != "instances")
        lines += [f"End to end ({p['instances']} instances, Acc15 of the refined pose from each "
                  f"box): {parts}", ""]
    if res.get("timing"):
        tm = res["timing"]
        lines += [f"Time per image ({tm['image']}, objects {tm['objects']} of "
                  f"{list(tm['templates'].values())} templates searched together, median of "
                  f"{tm['repeats']}): {tm['median_s']:.2f} s (LINE-2D {tm['line2d_median_s']:.2f}"
                  f" s, verification {tm['verify_median_s']:.2f} s)", ""]
    for box, sc in res["scores"].items():
        lines += [f"`{box}`:", "",
                  "| object | GTs | top-1 recall | any recall | AP50 | FP / image |",
                  "|---|---|---|---|---|---|"]
        for o, v in sc["objects"].items():
            lines.append(f"| {o} | {v['ground_truths']} | {100 * v['recall_top1']:.1f} % | "
                         f"{100 * v['recall_any']:.1f} % | {v['ap50']:.3f} | "
                         f"{v['fp_per_image']:.2f} |")
        lines.append("")
    return "\n".join(lines)
