"""Time of the refinement per detection, its settings side by side in one process.

    python benchmarks/refine_time.py --bank out/predict_bench/lm_bank_224_l2.h5 \\
        [--repeats 15] [--variant NAME=JSON ...] [--out out/refine_time]

One detection (the first LINEMOD cat frame of bop_mini, from its ground-truth box) is
predicted ``--repeats`` times under each refinement setting, the settings interleaved so that
a shared machine's noise falls on all alike; the first round warms the caches (template
features, numba) and is dropped. Reports the median ``refine_s`` per setting and its ratio to
PnP alone. Default settings: ``defaults`` (matcher.refine.DEFAULTS), ``pnp`` (no
featuremetric stage), ``fm_1_round``, ``fm_cost`` (every hypothesis aligned), ``ransac`` (the
defaults before robust PnP). The bank: the one ``benchmarks/predict.py --level 2`` renders.
Output: ``OUT/refine_time.json`` and a table on stdout.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {"defaults": {}, "pnp": {"featuremetric": 0}, "fm_1_round": {"fm_rounds": 1},
            "fm_cost": {"fm_select": "cost"},
            # the defaults before robust PnP: RANSAC on every template cell, the winner by
            # its inliers before the reseed round
            "ransac": {"pnp": "ransac", "match_points": 0, "fm_select": "pnp_inliers"}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bank", required=True, help="template bank of objects 5 and 6")
    ap.add_argument("--bop", default=str(ROOT.parent / "shared" / "data" / "bop_mini"))
    ap.add_argument("--checkpoint", default="pretrained")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=JSON",
                    help="another refine setting, e.g. 'few={\"featuremetric\": 8}'")
    ap.add_argument("--out", default="out/refine_time")
    args = ap.parse_args(argv)
    from matcher.evaluation.instances import gt_detections
    from matcher.prediction.inputs import read_image
    from matcher.prediction.predictor import Predictor
    from matcher.refine import Refiner

    variants = dict(VARIANTS)
    for v in args.variant:
        name, _, cfg = v.partition("=")
        try:
            variants[name] = json.loads(cfg)
        except json.JSONDecodeError as e:
            raise SystemExit(f"refine_time: --variant {v!r}: not NAME=JSON ({e})") from None
    bop = Path(args.bop)
    scene = bop / "lm" / "test" / "000006"
    d = gt_detections(scene, [0], (5, 6))[0]  # benchmarks/predict.py's first detection
    K = np.array(json.loads((scene / "scene_camera.json").read_text())[str(d["image_id"])]
                 ["cam_K"]).reshape(3, 3)
    rgb = read_image(scene / "rgb" / f"{d['image_id']:06d}.png")
    pred = Predictor(args.checkpoint, [Path(args.bank)], progress=False)
    refiners = {n: Refiner(pred.est.model, pred.est.templates, c) for n, c in variants.items()}
    times: dict[str, list[float]] = {n: [] for n in refiners}
    for rep in range(args.repeats + 1):
        for name, ref in refiners.items():
            pred.refiner = ref
            p = pred.predict(rgb, K, d["bbox"], obj_id=d["category_id"])
            if rep:
                times[name].append(p.timing["refine_s"])
    med = {n: float(np.median(t)) for n, t in times.items()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "refine_time.json").write_text(json.dumps(
        {"repeats": args.repeats, "variants": variants, "median_refine_s": med}, indent=1) + "\n")
    print(f"| setting | refinement per detection (median of {args.repeats}) | / PnP alone |")
    print("|---|---|---|")
    for n, m in med.items():
        print(f"| {n} `{json.dumps(variants[n])}` | {m * 1e3:.0f} ms | {m / med['pnp']:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
