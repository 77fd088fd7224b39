"""Detection from whole photos (``matcher.detection.detector``) against BOP ground truth.

    python benchmarks/detection.py --bank out/unseen/val/t_l2_ip36.h5 \\
        --split out/unseen/val/frames/test --distance-mm 350,650 --out out/det_bench/val
    python benchmarks/detection.py --bank out/predict_bench/lm_bank_224_l2.h5 \\
        --split ../shared/data/bop_mini/lm/test ../shared/data/bop_mini/lmo/test \\
        --distance-mm 600,1400 --out out/det_bench/bop_mini
    python benchmarks/detection.py --rescore out/det_bench/test/detection.json --out OUT

For every image of the split folders, the objects it is searched for are the annotated ones the
banks hold (BOP's convention: the targets are known, not their boxes). Per object: recall at IoU
0.5 of the top detection and of any kept detection, AP50 (all-point interpolated precision over
recall, VOC / COCO style at one IoU), false positives per image, against the whole-object boxes
(``bbox_obj``, BOP's default for 2D detection) and the visible ones (``bbox_visib``), each
scored on its own (``detection_scoring``); ground truths under ``--min-visib`` are neither
counted nor held against a detection that finds them (BOP's "ignored" instances). ``--poses``:
the end-to-end Acc15 from each object's top detection, from the ground-truth whole-object box
and from the visible box. ``--candidates``: every verified proposal kept too, to replay scoring
rules offline (``detection_rules.py``). ``--rescore``: an earlier run's detections scored
again. Writes ``OUT/detection.json`` (figures, config, every detection with its
score's parts) and ``OUT/detection.md``. ``--set KEY=VALUE`` overrides the detector's config
(``DEFAULTS``, JSON values).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from detection_scoring import BOX_KINDS, markdown, match, pose_summary, score

from matcher.data.bop import BopScene, list_scene_ids
from matcher.data.images import read_rgb
from matcher.detection.detector import Detector
from matcher.prediction.predictor import Predictor
from template_bank import Bank


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bank", nargs="+")
    ap.add_argument("--split", nargs="+", help="BOP split folder(s)")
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
    ap.add_argument("--candidates", action="store_true", help="also keep every verified "
                    "proposal of every image (obj_id, box, LINE-2D, Sim*, edges, margin)")
    ap.add_argument("--inliers", type=int, default=0, metavar="N", help="with --candidates: "
                    "the refinement's PnP inliers of the first N candidates of each object "
                    "appended to each (-1 after the first N; 0 where refinement fell back)")
    ap.add_argument("--rescore", metavar="DETECTION_JSON", help="score the detections of an "
                    "earlier run again (its banks, splits and config) instead of detecting")
    ap.add_argument("--poses", action="store_true", help="also pose each counted ground truth "
                    "end to end (its object's top detection, refined) and from its own box")
    args = ap.parse_args(argv)
    if not args.rescore and not (args.bank and args.split):
        ap.error("--bank and --split are required (or --rescore)")
    if args.inliers and not args.candidates:
        ap.error("--inliers goes with --candidates (the inliers are a column of each)")
    if args.inliers < 0:
        ap.error(f"--inliers must be >= 0, not {args.inliers}")
    if args.rescore and not Path(args.rescore).is_file():
        ap.error(f"--rescore {args.rescore}: no such file")
    return args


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
                gts = [[g.obj_id, *_boxes(info, im_id, k)] for k, g in
                       enumerate(scene.gt[im_id]) if g.obj_id in objects]
                poses = [g for g in scene.gt[im_id] if g.obj_id in objects]
                if gts:
                    yield (str(split), sid, im_id, scene.rgb_path(im_id),
                           np.asarray(scene.frame_camera(im_id).K), gts, poses)


def _boxes(info: dict, im_id: int, k: int) -> list:
    """``[bbox_obj, bbox_visib, visib_fract]`` of instance ``k``; a ``scene_gt_info`` without
    them (the bop_mini LINEMOD frames: unoccluded) gives the object's box twice and visibility
    1."""
    g = info.get(im_id, [{}] * (k + 1))[k]
    box = g.get("bbox_obj", g.get("bbox_visib"))
    return [box, g.get("bbox_visib", box), g.get("visib_fract", 1.0)]


def run(args) -> dict:
    cfg = _config(args)
    objects = set()
    for b in args.bank:
        with Bank(b) as bank:
            objects |= set(bank.object_ids)
    predictor = Predictor(args.checkpoint, args.bank, refine=args.poses or args.inliers > 0,
                          progress=True,
                          cache_dir=args.cache_dir)
    sym = {}
    for b in args.bank:
        with Bank(b) as bank:
            sym |= {o.obj_id: o.symmetry for o in bank.objects}
    det = Detector(predictor.est, args.bank, config=cfg, cache_dir=args.cache_dir)
    rows = []
    for split, sid, im_id, path, K, gts, gt_poses in _images(args.split, objects,
                                                             args.max_images):
        rgb = read_rgb(path)
        t0 = time.perf_counter()
        cands = det.candidates(rgb, K, sorted({g[0] for g in gts}))
        found = det.select(cands)
        dt = time.perf_counter() - t0
        pose_rows = _poses(predictor, rgb, K, found, gts, gt_poses, sym, args) \
            if args.poses else []
        rows.append({"split": split, "scene_id": sid, "im_id": im_id, "time_s": dt,
                     "poses": pose_rows, "gts": gts,
                     "detections": [dict(obj_id=d.obj_id, bbox=list(d.bbox), score=d.score,
                                         line2d=d.line2d, sim_star=d.sim_star,
                                         edges=d.edges, margin=d.margin) for d in found]})
        if args.candidates:
            seen: dict[int, int] = {}
            rank = []  # each candidate's place among its object's, in proposal order
            for d in cands:
                rank.append(seen.get(d.obj_id, 0))
                seen[d.obj_id] = rank[-1] + 1
            rows[-1]["candidates"] = [[d.obj_id, list(d.bbox), d.line2d, d.sim_star, d.edges,
                                       d.margin] + _inliers(predictor, rgb, K, d, r, args)
                                      for d, r in zip(cands, rank, strict=True)]
        _, gt_rank = match(rows[-1]["detections"], gts, args.min_visib, "bbox_obj")
        counted = sum(1 for g in gts if g[3] >= args.min_visib)
        print(f"{path.name} scene {sid}: {len(found)} detections, {dt:.2f} s, "
              f"found {len(gt_rank)}/{counted} (whole-object boxes)", flush=True)
    res = _summary(rows, det.cfg, args)
    if args.repeats and rows:
        res["timing"] = _timing(det, rows[0], sorted(objects), args.repeats)
    return res


def _inliers(predictor, rgb, K, d, rank: int, args) -> list:
    """``[inliers]`` of the refined pose from candidate ``d``'s box, -1 past the first
    ``--inliers`` candidates of its object (``rank``: its place among them); ``[]`` without
    ``--inliers``."""
    if not args.inliers:
        return []
    if rank >= args.inliers:
        return [-1]
    est = predictor.predict(rgb, K, d.bbox, obj_id=d.obj_id).estimates[0]
    return [int(est.inliers) if est.refined else 0]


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
    object's top detection, and of the poses from its own whole-object and visible boxes."""
    from posekit.geometry.pose_error import viewpoint_error_deg

    out = []
    for g, gt in zip(gts, gt_poses, strict=True):
        obj, box_obj, box_visib, visib = g
        if visib < args.min_visib:
            continue
        row = {"obj_id": obj}
        top = next((d for d in found if d.obj_id == obj), None)
        for name, box in (("detected", top.bbox if top else None), ("gt_bbox_obj", box_obj),
                          ("gt_bbox_visib", box_visib)):
            if box is None:
                row[name] = None
                continue
            e = predictor.predict(rgb, K, box, obj_id=obj).estimates[0]
            row[name] = float(viewpoint_error_deg(e.R_m2c, e.t_m2c, gt.R_m2c, gt.t_m2c,
                                                  sym.get(obj)))
        out.append(row)
    return out


def _summary(rows, cfg, args) -> dict:
    return {"scores": {box: score(rows, args.min_visib, box) for box in BOX_KINDS},
            "median_time_s": float(np.median([r["time_s"] for r in rows])) if rows else 0.0,
            "poses": pose_summary(rows), "config": cfg, "min_visib": args.min_visib,
            "banks": args.bank, "splits": args.split, "checkpoint": args.checkpoint,
            "images": rows}


def rescore(args) -> dict:
    """The detections of an earlier ``detection.json`` scored again, with the ground truth
    read afresh from its splits (a file written before the whole-object boxes were kept)."""
    old = json.loads(Path(args.rescore).read_text())
    objects = {g[0] for r in old["images"] for g in r["gts"]}
    fresh = {(s, sid, im): gts for s, sid, im, _, _, gts, _ in _images(old["splits"], objects, 0)}
    rows = []
    for r in old["images"]:
        gts = fresh[(r["split"], r["scene_id"], r["im_id"])]
        dets = sorted(r["detections"], key=lambda d: -d["score"])
        rows.append({**r, "gts": gts, "detections": dets})
    args.bank, args.split, args.checkpoint = old["banks"], old["splits"], old["checkpoint"]
    res = _summary(rows, old["config"], args)
    res["poses"] = old.get("poses", {})
    return res


def main(argv=None) -> int:
    args = parse_args(argv)
    res = rescore(args) if args.rescore else run(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "detection.json").write_text(json.dumps(res, indent=1) + "\n")
    (out / "detection.md").write_text(markdown(res))
    print(markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
