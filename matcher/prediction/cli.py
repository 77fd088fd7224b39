"""``python -m matcher.predict``: poses from 2D boxes, without ground truth, in BOP's format.

    # one photo, one box (x, y, w, h px), within one object of the bank
    python -m matcher.predict --checkpoint pretrained --bank cat_bank.h5 --image rgb.png \\
        --K 572.41,573.57,325.26,242.05 --box 331,130,64,63 --obj-id 6 --out out/pred
    # a BOP split folder and BOP default detections (CNOS, the BOP challenge's)
    python -m matcher.predict --checkpoint pretrained --bank bank.h5 --bop /data/lmo/test \\
        --detections dets.json --topk 5 --out out/pred_lmo
    # no box, no detections: the objects are found first (matcher.detection.detector)
    python -m matcher.predict --bank cat_bank.h5 --image rgb.png --K 572.41,573.57,325.26,242.05 \\
        --distance-mm 600,1400 --out out/pred_found
    python -m matcher.predict --bank bank.h5 --bop /data/lmo/test --out out/pred_lmo_found

Writes ``OUT/results.csv`` (BOP results format, ``matcher.prediction.results``: top-k per
detection, score = Sim*, time = seconds for the image: ours plus the detection's), ``poses.json``
(the same with the detection, the template's bank, row and in-plane angle, the time split),
``overlays/SSSSSS_IIIIII.png`` per image (``matcher.prediction.overlay``) and ``timing.json``
(medians of the split: crop, network, search, pose). With ``--obj-id`` / a detection's
``category_id`` the search is within that object; ``--any-object`` searches all objects of the
banks (recognition). The banks are box-cropped and indexed once (``matcher.data.bbox_banks``).
Without ``--box`` (one image) or ``--detections`` (a BOP folder) the bank's objects (or
``--obj-id``'s) are detected in each photo first, with the same network and banks
(``matcher.detection``; ``--distance-mm``, ``--det-threshold``, ``--max-per-object``), and each
detection is posed; an image where nothing is found adds no line and is counted in
``timing.json``.

Everything is written to ``OUT.partial`` and renamed at the end; bad input (a missing image, a
K that is not 4 numbers, a box of zero size or outside the image, detections in another format,
an object not in the banks) exits 2 before any work, naming the argument or file, with nothing
written to ``--out``; 130 when interrupted (nothing written).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from matcher import guard
from matcher.detection.cli import add_detector_args, detector_config
from matcher.detection.inputs import bank_objects
from matcher.nets.checkpoint import Checkpoint, CheckpointError
from matcher.prediction.inputs import (
    Detection,
    PredictError,
    check_box,
    image_hw,
    parse_box,
    parse_K,
    read_detections,
    read_image,
)
from matcher.search.scoring import DEFAULT_DELTA, Scoring, check_delta
from template_bank import Bank, BankError

TOOL = "matcher.predict"


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m matcher.predict",
                                 description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--checkpoint", default="pretrained",
                    help="a run directory, run/best, or pretrained[:NAME] (default: pretrained)")
    ap.add_argument("--bank", nargs="+", required=True, help="template bank(s) (HDF5)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--delta", type=float, help="Sim*'s occlusion threshold, a cosine in "
                    f"[0, 1) (default: the one the checkpoint records, else {DEFAULT_DELTA})")
    one = ap.add_argument_group("one image")
    one.add_argument("--image", help="RGB photo (PNG, JPEG)")
    one.add_argument("--K", help="intrinsics fx,fy,cx,cy in px")
    one.add_argument("--box", help="the object's box x,y,w,h in px (BOP convention); "
                     "without it the objects are detected first")
    one.add_argument("--obj-id", type=int, help="search (and detect) only this object")
    one.add_argument("--scene-id", type=int, default=0, help="scene_id written to the results")
    one.add_argument("--im-id", type=int, default=0, help="im_id written to the results")
    bop = ap.add_argument_group("a BOP split folder")
    bop.add_argument("--bop", help="split folder (e.g. lmo/test) with SSSSSS/rgb, scene_camera")
    bop.add_argument("--detections", help="BOP default-detections JSON (without it: every "
                     "image of the folder, its objects detected first)")
    bop.add_argument("--min-score", type=float, default=0.0, help="skip weaker detections")
    ap.add_argument("--any-object", action="store_true",
                    help="search every object of the banks, not the detection's category")
    ap.add_argument("--topk", type=int, default=1, help="estimates per detection")
    ap.add_argument("--no-refine", action="store_true",
                    help="the coarse pose of the best template alone (default: refined by PnP "
                         "on local-feature matches and a featuremetric alignment, "
                         "matcher.refine; an unsupported refinement "
                         "keeps the coarse pose and is counted in timing.json)")
    ap.add_argument("--box-scale", type=float, default=1.0,
                    help="crop square side = max(w, h) * this (queries and templates)")
    ap.add_argument("--models", help="folder of obj_XXXXXX.ply meshes for the overlays "
                                     "(default: the folder the bank was rendered from)")
    ap.add_argument("--no-overlays", action="store_true", help="skip the overlay images")
    ap.add_argument("--cache-dir", help="where box-cropped banks are cached (default: beside "
                                        "each bank)")
    ap.add_argument("--precision", default="float32", choices=("float32", "bfloat16"),
                    help="arithmetic of the templates' features when a bank is indexed the "
                         "first time (bfloat16: 1.7x faster on CPU; matcher.nets.inference)")
    ap.add_argument("--device", type=guard.device_arg, default="cpu")
    ap.add_argument("--resize", action="store_true",
                    help="enlarge a bank smaller than the model's input size (refused without "
                         "it: render banks at about twice the model's size)")
    ap.add_argument("--overwrite", action="store_true", help="replace a previous prediction")
    ap.add_argument("--quiet", action="store_true")
    add_detector_args(ap)
    args = ap.parse_args(argv)
    single = [a for a in ("image", "K", "box") if getattr(args, a) is not None]
    if args.bop or args.detections:
        if single or args.obj_id is not None:
            ap.error("--bop/--detections exclude --image/--K/--box/--obj-id")
        if not args.bop:
            ap.error("--detections needs --bop")
    elif not (args.image and args.K):
        ap.error("give --image and --K (with --box, or detected) or --bop (with --detections, "
                 "or detected)")
    if args.topk < 1:
        ap.error(f"--topk must be >= 1, got {args.topk}")
    return args


# ------------------------------------------------------------------ inputs, checked first
def _frame(split: Path, scene_id: int, im_id: int):
    from matcher.data.bop import BopScene

    scene = BopScene(split, scene_id)
    path = scene.rgb_path(im_id)
    if path is None:
        raise PredictError(f"--bop {split}: no rgb image {im_id} in scene {scene_id}")
    return path, np.asarray(scene.frame_camera(im_id).K, np.float64)


def scoring_of(args) -> Scoring | None:
    """``--delta`` as a Scoring; None when not given (the checkpoint's applies)."""
    if args.delta is None:
        return None
    try:
        return Scoring(check_delta(args.delta, "--delta"))
    except ValueError as err:
        raise PredictError(str(err)) from None


def plan(args) -> list[dict]:
    """Every image to process: path, K, scene / image ids and its detections (all checked)."""
    have = bank_objects(args.bank, PredictError)
    scoring_of(args)
    if detecting(args):
        return _detection_plan(args, have)
    if args.image:
        box = parse_box(args.box)
        check_box(box, image_hw(args.image), "--box")
        if args.obj_id is not None and args.obj_id not in have:
            raise PredictError(f"--obj-id {args.obj_id}: not in the banks (objects "
                               f"{sorted(have)})")
        det = Detection(args.scene_id, args.im_id, args.obj_id, box)
        return [{"path": Path(args.image), "K": parse_K(args.K), "dets": [det]}]
    split = Path(args.bop)
    if not split.is_dir():
        raise PredictError(f"--bop {split}: not a folder")
    by_image = defaultdict(list)
    for i, d in enumerate(read_detections(args.detections)):
        if d.score < args.min_score:
            continue
        if not args.any_object and d.obj_id not in have:
            raise PredictError(f"{args.detections}: entry {i}: category_id {d.obj_id} is not in "
                               f"the banks (objects {sorted(have)}); use --any-object")
        by_image[(d.scene_id, d.im_id)].append(d)
    if not by_image:  # an empty result, not an error: a detector may find nothing
        print(f"warning: {args.detections}: no detection with score >= --min-score "
              f"{args.min_score:g}: the results are empty", file=sys.stderr)
    images = []
    for (scene_id, im_id), dets in sorted(by_image.items()):
        path, K = _frame(split, scene_id, im_id)
        hw = image_hw(path)
        for d in dets:
            check_box(d.bbox, hw, f"{args.detections}: scene {scene_id} image {im_id}")
        images.append({"path": path, "K": K, "dets": dets})
    return images


def detecting(args) -> bool:
    """No box and no detections given: the objects are detected first."""
    return (args.image and args.box is None) or (args.bop and not args.detections)


def _detection_plan(args, have: set[int]) -> list[dict]:
    """The images of the detect-first path, checked (``matcher.detection.inputs``); ``dets``
    None: found when the image is processed."""
    from matcher.detection.inputs import DetectError, detection_images

    args.detector_config = detector_config(args)  # checked before any work
    try:
        images, obj_ids = detection_images(argparse.Namespace(
            bank=args.bank, obj_id=[args.obj_id] if args.obj_id is not None else None,
            bop=args.bop, image=args.image, K=args.K, scene_id=args.scene_id,
            im_id=args.im_id))
    except DetectError as err:
        raise PredictError(str(err)) from None
    return [{"path": im["path"], "K": im["K"], "dets": None, "obj_ids": obj_ids,
             "scene_id": im["scene_id"], "im_id": im["im_id"]} for im in images]


def _detected(image: dict, rgb: np.ndarray, detector) -> list[Detection]:
    t0 = time.perf_counter()
    found = detector.detect(rgb, image["K"], image["obj_ids"])
    dt = time.perf_counter() - t0
    return [Detection(image["scene_id"], image["im_id"], d.obj_id, d.bbox, d.score, dt)
            for d in found]


# ------------------------------------------------------------------ the work
def _overlay_items(pred, det, predictor, meshes, args) -> dict:
    from matcher.prediction.overlay import find_mesh

    top = pred.estimates[0]
    if top.obj_id not in meshes:
        with Bank(top.bank) as bank:
            cfg = bank.config
            obj = {o.obj_id: o for o in bank.objects}[top.obj_id]
        meshes[top.obj_id] = (find_mesh(top.obj_id, obj.mesh_units, args.models, cfg),
                              obj.diameter_mm)
    mesh, diameter = meshes[top.obj_id]
    return {"box": det.bbox, "label": f"obj {top.obj_id} {top.score:.2f}", "crop": pred.crop_rgb,
            "template": predictor.est.templates.image(top.template), "R_m2c": top.R_m2c,
            "t_m2c": top.t_m2c, "mesh": mesh, "diameter_mm": diameter}


def _one_image(image: dict, predictor, args, tmp: Path, meshes: dict, detector=None):
    from matcher.detection.overlay import save_png
    from matcher.prediction.overlay import overlay_image
    from matcher.prediction.results import ResultRow

    rgb = read_image(image["path"])
    if image["dets"] is None:
        image = {**image, "dets": _detected(image, rgb, detector)}
    t0 = time.perf_counter()
    preds = [predictor.predict(rgb, image["K"], d.bbox, k=args.topk,
                               obj_id=None if args.any_object else d.obj_id)
             for d in image["dets"]]
    elapsed = time.perf_counter() - t0
    det_time = max([d.time_s for d in image["dets"]] + [0.0])
    rows, records = [], []
    for n, (d, pred) in enumerate(zip(image["dets"], preds, strict=True)):
        for rank, e in enumerate(pred.estimates):
            rows.append(ResultRow(d.scene_id, d.im_id, e.obj_id, e.score, e.R_m2c, e.t_m2c,
                                  elapsed + det_time))
            records.append({"scene_id": d.scene_id, "im_id": d.im_id, "detection": n,
                            "det_obj_id": d.obj_id, "det_bbox": list(d.bbox),
                            "det_score": d.score, "rank": rank, "obj_id": e.obj_id,
                            "score": e.score, "R_m2c": e.R_m2c, "t_m2c_mm": e.t_m2c,
                            "template_bank": e.bank, "template_row": e.bank_row,
                            "inplane_deg": e.inplane_deg, "refined": e.refined,
                            "refine_inliers": e.inliers, "timing_s": pred.timing})
    if not args.no_overlays and image["dets"]:
        d0 = image["dets"][0]
        items = [_overlay_items(p, d, predictor, meshes, args)
                 for d, p in zip(image["dets"], preds, strict=True)]
        (tmp / "overlays").mkdir(exist_ok=True)
        save_png(tmp / "overlays" / f"{d0.scene_id:06d}_{d0.im_id:06d}.png",
                 overlay_image(rgb, image["K"], items))
    return rows, records, [p.timing for p in preds]


def predict(args) -> tuple[Path, int]:
    from tqdm import tqdm

    from matcher.prediction.predictor import Predictor
    from matcher.prediction.results import save_poses_json, save_results_csv

    out = Path(args.out)
    images = plan(args)
    guard.check_report_out(out, args.overwrite, TOOL)
    ck = Checkpoint.resolve(args.checkpoint)  # once; the predictor and its search share it
    predictor = Predictor(ck, args.bank, box_scale=args.box_scale,
                          cache_dir=args.cache_dir, device=args.device, progress=not args.quiet,
                          precision=args.precision, scoring=scoring_of(args),
                          resize=args.resize, refine=not args.no_refine)
    detector = None
    if detecting(args):
        from matcher.detection.detector import Detector

        detector = Detector(predictor.est, args.bank, box_scale=args.box_scale,
                            config=args.detector_config, cache_dir=args.cache_dir)
    tmp = guard.start_report(out, TOOL)
    rows, records, timings, meshes, empty = [], [], [], {}, 0
    for image in tqdm(images, desc="predict", unit="image", disable=args.quiet):
        r, rec, tim = _one_image(image, predictor, args, tmp, meshes, detector)
        rows += r
        records += rec
        timings += tim
        empty += not r
    save_results_csv(tmp / "results.csv", rows)
    save_poses_json(tmp / "poses.json", records)
    split = {k: float(np.median([t[k] for t in timings])) for k in (timings or [{}])[0]}
    (tmp / "timing.json").write_text(json.dumps(
        {"detections": len(timings), "median_s": split, "total_median_s": sum(split.values()),
         "refined": not args.no_refine, "refine_fallbacks": sum(
             1 for r in records if r["rank"] == 0 and not r["refined"]) if not args.no_refine
         else 0,
         "detected": detector is not None, "images": len(images),
         "images_without_detection": empty,
         "checkpoint": str(args.checkpoint), "scoring": predictor.est.scoring.as_dict(),
         "banks": [str(b) for b in predictor.banks]},
        indent=1) + "\n")
    return guard.finish_report(tmp, out, args.overwrite, TOOL), len(rows)


def main(argv=None) -> int:
    args = parse_args(argv)
    done = {}

    def work():
        done["out"] = predict(args)

    rc = guard.run_report_cli(TOOL, Path(args.out), work, bad_input=(
        PredictError, BankError, CheckpointError, guard.OutputError, OSError, ValueError))
    if rc == 0:
        out, n = done["out"]
        if n == 0 and detecting(args):
            print(f"{out / 'results.csv'}: no object detected above the threshold: no "
                  f"estimate (the file has its header only)")
        else:
            print(f"{out / 'results.csv'}: {n} estimates; overlays in {out / 'overlays'}")
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
