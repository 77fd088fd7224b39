"""``python -m matcher.detect``: 2D detections of a bank's objects in whole photos, no box needed.

    # one photo: every object of the bank(s), or --obj-id N ...
    python -m matcher.detect --bank bank.h5 --image rgb.png --K 572.41,573.57,325.26,242.05 \\
        --distance-mm 600,1400 --out out/det
    # every image of a BOP split folder (SSSSSS/rgb, scene_camera.json)
    python -m matcher.detect --bank bank.h5 --bop /data/lmo/test --out out/det_lmo

Writes ``OUT/detections.json`` (BOP default detections, ``matcher.detection.bop_detections``:
the input of ``matcher.predict --detections``), ``overlays/SSSSSS_IIIIII.png`` (the boxes over
each photo) and ``timing.json`` (medians per image). The method and its defaults:
``matcher.detection.detector`` (docs/detection.md). The banks are box-cropped and indexed once,
as ``matcher.predict`` does (``matcher.data.bbox_banks``).

Bad input (an image whose size does not fit K's principal point, a bank without templates or
masks, an object not in the banks, a malformed ``--distance-mm``) exits 2 before any work, naming
the argument or file, with nothing written to ``--out``; no detection above the threshold is an
empty ``detections.json``, a line saying so and exit 0; 130 when interrupted (nothing written).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from matcher import guard
from matcher.detection.bop_detections import Detection, save_detections
from matcher.detection.detector import DEFAULTS
from matcher.detection.inputs import DetectError, check_K_fits, detection_images, parse_range
from matcher.nets.checkpoint import Checkpoint, CheckpointError
from template_bank import BankError

TOOL = "matcher.detect"


def add_detector_args(ap: argparse.ArgumentParser) -> None:
    """The detector's options, shared with ``matcher.predict`` (which detects without a box)."""
    g = ap.add_argument_group("detection (matcher.detection.detector)")
    lo, hi = DEFAULTS["distance_mm"]
    g.add_argument("--distance-mm", help=f"the objects' distance range MIN,MAX in mm, which "
                   f"sets the template scales (default {lo:g},{hi:g})")
    g.add_argument("--det-threshold", type=float, help="detection score threshold in [0, 1] "
                   f"(default {DEFAULTS['score_threshold']})")
    g.add_argument("--max-per-object", type=int, help="detections kept per object and image "
                   f"(default {DEFAULTS['max_per_object']})")


def detector_config(args) -> dict:
    """The overrides of ``DEFAULTS`` the command line gives (checked: ``DetectError``)."""
    cfg = {}
    if args.distance_mm is not None:
        cfg["distance_mm"] = parse_range(args.distance_mm, "--distance-mm")
    if args.det_threshold is not None:
        if not 0.0 <= args.det_threshold <= 1.0:
            raise DetectError(f"--det-threshold must be in [0, 1], got {args.det_threshold}")
        cfg["score_threshold"] = float(args.det_threshold)
    if args.max_per_object is not None:
        if args.max_per_object < 1:
            raise DetectError(f"--max-per-object must be >= 1, got {args.max_per_object}")
        cfg["max_per_object"] = int(args.max_per_object)
    return cfg


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m matcher.detect",
                                 description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--checkpoint", default="pretrained",
                    help="the network that verifies proposals (default: pretrained)")
    ap.add_argument("--bank", nargs="+", required=True, help="template bank(s) (HDF5)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--image", help="RGB photo (PNG, JPEG)")
    ap.add_argument("--K", help="its intrinsics fx,fy,cx,cy in px")
    ap.add_argument("--scene-id", type=int, default=0, help="scene_id written with --image")
    ap.add_argument("--im-id", type=int, default=0, help="image_id written with --image")
    ap.add_argument("--bop", help="BOP split folder (SSSSSS/rgb, scene_camera.json)")
    ap.add_argument("--obj-id", type=int, nargs="+", help="detect only these objects")
    add_detector_args(ap)
    ap.add_argument("--cache-dir", help="where box-cropped banks are cached")
    ap.add_argument("--no-overlays", action="store_true", help="skip the overlay images")
    ap.add_argument("--overwrite", action="store_true", help="replace a previous --out")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if bool(args.bop) == bool(args.image):
        ap.error("give --image with --K, or --bop")
    if args.image and not args.K:
        ap.error("--image needs --K")
    return args


def detect(args) -> tuple[Path, int]:
    from tqdm import tqdm

    from matcher.data.bbox_banks import bbox_bank
    from matcher.data.images import read_rgb
    from matcher.detection.detector import Detector
    from matcher.detection.overlay import boxes_image, save_png
    from matcher.engine.estimator import PoseEstimator

    out = Path(args.out)
    images, obj_ids = detection_images(args)
    cfg = detector_config(args)
    guard.check_report_out(out, args.overwrite, TOOL)
    ck = Checkpoint.resolve(args.checkpoint)
    crops = [bbox_bank(b, ck.input_size, 1.0, args.cache_dir, not args.quiet) for b in args.bank]
    estimator = PoseEstimator(ck, crops, progress=not args.quiet)
    detector = Detector(estimator, args.bank, config=cfg, cache_dir=args.cache_dir)
    tmp = guard.start_report(out, TOOL)
    rows, times = [], []
    for im in tqdm(images, desc="detect", unit="image", disable=args.quiet):
        rgb = read_rgb(im["path"], DetectError)
        check_K_fits(im["K"], rgb.shape[:2], im["what"])
        t0 = time.perf_counter()
        found = detector.detect(rgb, im["K"], obj_ids)
        dt = time.perf_counter() - t0
        times.append({"total_s": dt, "line2d_s": detector.timing.line2d_s,
                      "verify_s": detector.timing.verify_s})
        rows += [Detection(im["scene_id"], im["im_id"], d.obj_id, d.bbox, d.score, dt)
                 for d in found]
        if not args.no_overlays:
            (tmp / "overlays").mkdir(exist_ok=True)
            save_png(tmp / "overlays" / f"{im['scene_id']:06d}_{im['im_id']:06d}.png",
                     boxes_image(rgb, found))
    save_detections(tmp / "detections.json", rows)
    med = {k: float(np.median([t[k] for t in times])) for k in times[0]} if times else {}
    (tmp / "timing.json").write_text(json.dumps(
        {"images": len(images), "detections": len(rows), "median_s": med,
         "config": detector.cfg, "checkpoint": str(args.checkpoint)}, indent=1) + "\n")
    return guard.finish_report(tmp, out, args.overwrite, TOOL), len(rows)


def main(argv=None) -> int:
    args = parse_args(argv)
    done = {}

    def work():
        done["out"] = detect(args)

    rc = guard.run_report_cli(TOOL, Path(args.out), work, bad_input=(
        DetectError, BankError, CheckpointError, guard.OutputError, OSError, ValueError))
    if rc == 0:
        out, n = done["out"]
        if n == 0:
            print(f"{out / 'detections.json'}: no detection above the threshold (score >= "
                  f"{detector_config(args).get('score_threshold', DEFAULTS['score_threshold'])}"
                  f"): the file is an empty list")
        else:
            print(f"{out / 'detections.json'}: {n} detections; overlays in {out / 'overlays'}")
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
