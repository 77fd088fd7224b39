"""Detection from whole photos (``matcher.detection.detector``) against BOP ground truth.

    python benchmarks/detection.py --bank out/unseen/val/t_l2_ip36.h5 \\
        --split out/unseen/val/frames/test --distance-mm 350,650 --out out/det_bench/val
    python benchmarks/detection.py --bank out/predict_bench/lm_bank_224_l2.h5 \\
        --split ../shared/data/bop_mini/lm/test ../shared/data/bop_mini/lmo/test \\
        --distance-mm 600,1400 --out out/det_bench/bop_mini

For every image of the split folders, the objects it is searched for are the annotated ones the
banks hold (BOP's convention: the targets are known, not their boxes). Per object: recall at IoU
0.5 of the top detection and of any kept detection, AP50 (all-point interpolated precision over
recall, VOC / COCO style at one IoU), false positives per image; ground truths under
``--min-visib`` are neither counted nor held against a detection that finds them (BOP's
"ignored" instances). Writes ``OUT/detection.json`` (figures, config, every detection with its
score's parts) and ``OUT/detection.md``. ``--set KEY=VALUE`` overrides the detector's config
(``DEFAULTS``, JSON values).
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from matcher.data.bop import BopScene, list_scene_ids
from matcher.data.images import read_rgb
from matcher.detection.boxes import iou_matrix
from matcher.detection.detector import Detector
from matcher.prediction.predictor import Predictor
from template_bank import Bank


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bank", nargs="+", required=True)
    ap.add_argument("--split", nargs="+", required=True, help="BOP split folder(s)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--checkpoint", default="pretrained")
    ap.add_argument("--cache-dir", help="box-cropped banks and LINE-2D templates (default: "
                    "beside each bank)")
    ap.add_argument("--distance-mm", help="MIN,MAX (the detector's distance_mm)")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--max-images", type=int, default=0, help="per scene (0: all)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--repeats", type=int, default=0, help="time the detection of every "
                    "object of the banks on the first image this many times (medians)")
    ap.add_argument("--poses", action="store_true", help="also pose each counted ground truth "
                    "end to end (its object's top detection, refined) and from its own box")
    return ap.parse_args(argv)


def _config(args) -> dict:
    cfg = {}
    if args.distance_mm:
        cfg["distance_mm"] = [float(v) for v in args.distance_mm.split(",")]
    for pair in args.set:
        key, _, value = pair.partition("=")
        try:
            cfg[key] = json.loads(value)
        except json.JSONDecodeError:
            cfg[key] = value
    return cfg


def _images(splits, objects: set[int], max_images: int):
    for split in splits:
        for sid in list_scene_ids(Path(split)):
            scene = BopScene(Path(split), sid)
            info = scene.gt_info or {}
            for n, im_id in enumerate(sorted(scene.gt)):
                if max_images and n >= max_images:
                    break
                gts = [(g.obj_id, _box_info(info, im_id, k)) for k, g in
                       enumerate(scene.gt[im_id]) if g.obj_id in objects]
                poses = [g for g in scene.gt[im_id] if g.obj_id in objects]
                if gts:
                    yield (str(split), sid, im_id, scene.rgb_path(im_id),
                           np.asarray(scene.frame_camera(im_id).K), gts, poses)


def _box_info(info: dict, im_id: int, k: int) -> dict:
    """The visible box and fraction of instance ``k``; a ``scene_gt_info`` without them (the
    bop_mini LINEMOD frames: unoccluded) gives the object's box and visibility 1."""
    g = info.get(im_id, [{}] * (k + 1))[k]
    return {"bbox_visib": g.get("bbox_visib", g.get("bbox_obj")),
            "visib_fract": g.get("visib_fract", 1.0)}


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


def _match(found, gts, min_visib: float):
    """Per detection: 1 true positive, 0 false positive, -1 ignored (an under-visible GT);
    per counted GT: the rank of the detection that found it (None if none)."""
    flags, gt_rank = [], {}
    by_obj = defaultdict(list)
    for d in found:
        by_obj[d.obj_id].append(d)
    for obj, dets in by_obj.items():
        boxes = [(k, g) for k, (o, g) in enumerate(gts) if o == obj]
        taken = set()
        for rank, d in enumerate(dets):  # best first (detect() sorts)
            ious = iou_matrix([d.bbox], [g["bbox_visib"] for _, g in boxes])[0] \
                if boxes else np.zeros(0)
            flag = 0
            for j in np.argsort(-ious):
                k, g = boxes[j]
                if ious[j] < 0.5 or k in taken:
                    continue
                taken.add(k)
                flag = 1 if g["visib_fract"] >= min_visib else -1
                if flag == 1:
                    gt_rank[k] = rank
                break
            flags.append((d, flag))
    return flags, gt_rank


def run(args) -> dict:
    cfg = _config(args)
    objects = set()
    for b in args.bank:
        with Bank(b) as bank:
            objects |= set(bank.object_ids)
    predictor = Predictor(args.checkpoint, args.bank, refine=args.poses, progress=True,
                          cache_dir=args.cache_dir)
    sym = {}
    for b in args.bank:
        with Bank(b) as bank:
            sym |= {o.obj_id: o.symmetry for o in bank.objects}
    det = Detector(predictor.est, args.bank, config=cfg, cache_dir=args.cache_dir)
    per_obj = defaultdict(lambda: {"scores": [], "tp": [], "n_pos": 0, "top1": 0, "any": 0,
                                   "fp": 0, "images": 0})
    rows, times = [], []
    for split, sid, im_id, path, K, gts, gt_poses in _images(args.split, objects,
                                                             args.max_images):
        rgb = read_rgb(path)
        targets = sorted({o for o, _ in gts})
        t0 = time.perf_counter()
        found = det.detect(rgb, K, targets)
        times.append(time.perf_counter() - t0)
        flags, gt_rank = _match(found, gts, args.min_visib)
        for o in targets:
            s = per_obj[o]
            s["images"] += 1
            s["n_pos"] += sum(1 for oo, g in gts if oo == o and g["visib_fract"] >= args.min_visib)
        for k, rank in gt_rank.items():
            s = per_obj[gts[k][0]]
            s["any"] += 1
            s["top1"] += rank == 0
        for d, flag in flags:
            if flag >= 0:
                per_obj[d.obj_id]["scores"].append(d.score)
                per_obj[d.obj_id]["tp"].append(flag)
                per_obj[d.obj_id]["fp"] += flag == 0
        pose_rows = _poses(predictor, rgb, K, found, gts, gt_poses, sym, args) \
            if args.poses else []
        rows.append({"split": split, "scene_id": sid, "im_id": im_id, "time_s": times[-1],
                     "poses": pose_rows,
                     "gts": [[o, g["bbox_visib"], g["visib_fract"]] for o, g in gts],
                     "detections": [dict(obj_id=d.obj_id, bbox=list(d.bbox), score=d.score,
                                         line2d=d.line2d, sim_star=d.sim_star,
                                         edges=d.edges, margin=d.margin,
                                         flag=f) for d, f in flags]})
        counted = sum(1 for _, g in gts if g["visib_fract"] >= args.min_visib)
        print(f"{path.name} scene {sid}: {len(found)} detections, {times[-1]:.2f} s, "
              f"found {len(gt_rank)}/{counted}", flush=True)
    res = _summary(per_obj, rows, times, det.cfg, args)
    if args.repeats and rows:
        res["timing"] = _timing(det, rows[0], sorted(objects), args.repeats)
    return res


def _timing(det, row: dict, obj_ids, repeats: int) -> dict:
    """Every object of the banks searched in one image, ``repeats`` times after a warm-up."""
    scene = BopScene(Path(row["split"]), row["scene_id"])
    rgb = read_rgb(scene.rgb_path(row["im_id"]))
    K = np.asarray(scene.frame_camera(row["im_id"]).K)
    det.detect(rgb, K, obj_ids)
    walls, parts = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        det.detect(rgb, K, obj_ids)
        walls.append(time.perf_counter() - t0)
        parts.append((det.timing.line2d_s, det.timing.verify_s))
    return {"image": f"{row['split']} {row['scene_id']}/{row['im_id']}", "objects": obj_ids,
            "templates": {o: int(len(det.est.templates.select([o]))) for o in obj_ids},
            "repeats": repeats, "median_s": float(np.median(walls)),
            "line2d_median_s": float(np.median([p[0] for p in parts])),
            "verify_median_s": float(np.median([p[1] for p in parts]))}


def _poses(predictor, rgb, K, found, gts, gt_poses, sym, args) -> list[dict]:
    """Per counted ground truth: the view error (deg, the paper's) of the refined pose of its
    object's top detection, and of the pose from its own visible box."""
    from posekit.geometry.pose_error import viewpoint_error_deg

    out = []
    for (obj, g), gt in zip(gts, gt_poses, strict=True):
        if g["visib_fract"] < args.min_visib:
            continue
        row = {"obj_id": obj}
        top = next((d for d in found if d.obj_id == obj), None)
        for name, box in (("detected", top.bbox if top else None), ("gt_box", g["bbox_visib"])):
            if box is None:
                row[name] = None
                continue
            e = predictor.predict(rgb, K, box, obj_id=obj).estimates[0]
            row[name] = float(viewpoint_error_deg(e.R_m2c, e.t_m2c, gt.R_m2c, gt.t_m2c,
                                                  sym.get(obj)))
        out.append(row)
    return out


def _pose_summary(rows) -> dict:
    poses = [p for r in rows for p in r.get("poses", [])]
    if not poses:
        return {}
    n = len(poses)
    return {"instances": n, **{f"acc15_{k}": sum(1 for p in poses if p[k] is not None
                                                 and p[k] < 15) / n
                               for k in ("detected", "gt_box")}}


def _summary(per_obj, rows, times, cfg, args) -> dict:
    objs = {}
    for o, s in sorted(per_obj.items()):
        n = max(s["n_pos"], 1)
        objs[o] = {"ground_truths": s["n_pos"], "images": s["images"],
                   "recall_top1": s["top1"] / n, "recall_any": s["any"] / n,
                   "ap50": average_precision(s["scores"], s["tp"], s["n_pos"]),
                   "fp_per_image": s["fp"] / max(s["images"], 1)}
    n_pos = sum(s["n_pos"] for s in per_obj.values())
    total = {"ground_truths": n_pos,
             "recall_top1": sum(s["top1"] for s in per_obj.values()) / max(n_pos, 1),
             "recall_any": sum(s["any"] for s in per_obj.values()) / max(n_pos, 1),
             "mean_ap50": float(np.nanmean([v["ap50"] for v in objs.values()])) if objs else 0,
             "fp_per_image": sum(s["fp"] for s in per_obj.values()) / max(len(rows), 1),
             "median_time_s": float(np.median(times)) if times else 0.0, "images": len(rows)}
    return {"total": total, "objects": objs, "poses": _pose_summary(rows), "config": cfg,
            "min_visib": args.min_visib,
            "banks": args.bank, "splits": args.split, "checkpoint": args.checkpoint,
            "images": rows}


def _markdown(res: dict) -> str:
    t = res["total"]
    se = np.sqrt(t["recall_top1"] * (1 - t["recall_top1"]) / max(t["ground_truths"], 1))
    lines = [f"Detection, {t['images']} images, {t['ground_truths']} ground truths with "
             f"visibility >= {res['min_visib']}: top-1 recall@0.5 {100 * t['recall_top1']:.1f} "
             f"+- {100 * se:.1f} %, any-kept recall {100 * t['recall_any']:.1f} %, mean AP50 "
             f"{t['mean_ap50']:.3f}, {t['fp_per_image']:.2f} false positives per image, "
             f"{t['median_time_s']:.2f} s per image (median)", ""]
    if res["poses"]:
        p = res["poses"]
        lines += [f"End to end ({p['instances']} instances, refined poses): Acc15 "
                  f"{100 * p['acc15_detected']:.1f} % from the top detection of each object, "
                  f"{100 * p['acc15_gt_box']:.1f} % from the ground-truth boxes", ""]
    if res.get("timing"):
        tm = res["timing"]
        lines += [f"Time per image ({tm['image']}, objects {tm['objects']} of "
                  f"{list(tm['templates'].values())} templates searched together, median of "
                  f"{tm['repeats']}): {tm['median_s']:.2f} s (LINE-2D {tm['line2d_median_s']:.2f}"
                  f" s, verification {tm['verify_median_s']:.2f} s)", ""]
    lines += ["| object | GTs | top-1 recall | any recall | AP50 | FP / image |",
              "|---|---|---|---|---|---|"]
    for o, v in res["objects"].items():
        lines.append(f"| {o} | {v['ground_truths']} | {100 * v['recall_top1']:.1f} % | "
                     f"{100 * v['recall_any']:.1f} % | {v['ap50']:.3f} | "
                     f"{v['fp_per_image']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = parse_args(argv)
    res = run(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "detection.json").write_text(json.dumps(res, indent=1) + "\n")
    (out / "detection.md").write_text(_markdown(res))
    print(_markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
