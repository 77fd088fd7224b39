"""The bop_mini real instances from their 2D boxes alone, coarse and refined, and the time of
one prediction on a 640x480 image.

    python benchmarks/predict.py --out out/predict_bench [--checkpoint pretrained] \\
        [--bank out/predict_bench/lm_bank.h5] [--level 3] [--bop ../shared/data/bop_mini]

Renders (once, unless ``--bank``) the LINEMOD can and cat at the model's input size on the upper
hemisphere, icosphere ``--level`` (3: 301 views) x 36 in-plane rotations (box crops keep the
in-plane angle), writes BOP default detections from the frames' ``scene_gt_info`` boxes
(``bbox_visib``, else ``bbox_obj``: what a detector gives, no pose), runs ``python -m
matcher.predict`` on the LINEMOD cat frames 0, 32, 500 and the LM-O frame (can + cat) with its
default PnP refinement and with ``--no-refine``, and scores the estimates against the ground
truth: viewing-direction error (the paper's, Acc15), rotation and translation errors, BOP's
MSPD (px at 640 px width; its thresholds are 5 .. 50 px), recognition with ``--any-object``.
Then times the prediction of one detection ``--repeats`` times in one process (medians of crop /
network / search / pose / refine). Output: ``OUT/predict.md`` and ``OUT/predict.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from matcher.evaluation.instances import gt_detections, scene_K, score_instances

ROOT = Path(__file__).resolve().parents[1]
FRAMES = {"lm": (6, [0, 32, 500]), "lmo": (2, [3])}  # split: (scene, images)
OBJECTS = (5, 6)  # can, cat: the bop_mini objects with CAD models


def detections(bop: Path, split: str) -> list[dict]:
    scene, images = FRAMES[split]
    return gt_detections(bop / split / "test" / f"{scene:06d}", images, OBJECTS)


def run(cmd) -> None:
    print("$", " ".join(str(c) for c in cmd).replace(sys.executable, "python"), flush=True)
    subprocess.run([str(c) for c in cmd], cwd=ROOT, check=True)


def timing(args, bank: Path, bop: Path) -> dict:
    """One detection (the first LINEMOD cat frame), ``--repeats`` times in one process."""
    from matcher.prediction.inputs import read_image
    from matcher.prediction.predictor import Predictor

    d = detections(bop, "lm")[0]
    cam = json.loads((bop / "lm" / "test" / "000006" / "scene_camera.json").read_text())
    K = np.array(cam[str(d["image_id"])]["cam_K"]).reshape(3, 3)
    path = bop / "lm" / "test" / "000006" / "rgb" / f"{d['image_id']:06d}.png"
    pred = Predictor(args.checkpoint, [bank], progress=False)
    split, walls = [], []
    for _ in range(args.repeats + 1):  # the first call warms up (numba, allocator)
        t0 = time.perf_counter()
        rgb = read_image(path)
        p = pred.predict(rgb, K, d["bbox"], obj_id=d["category_id"])
        walls.append(time.perf_counter() - t0)
        split.append(p.timing)
    med = {k: float(np.median([s[k] for s in split[1:]])) for k in split[0]}
    return {"repeats": args.repeats, "median_s": med, "wall_median_s":
            float(np.median(walls[1:])), "first_call_s": walls[0], "templates_searched":
            int(len(pred.est.templates.select([d["category_id"]])))}


def table(rows: list[dict]) -> list[str]:
    out = ["| frame | object | pose | found (any object) | view error | rotation error | "
           "translation error (depth) | MSPD | Acc15 |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['split']} {r['scene_id']}/{r['im_id']} | {r['obj_id']} | {r['pose']} | "
                   f"{r['any_object']} | {r['view_err_deg']:.1f} deg | {r['rot_err_deg']:.1f} deg"
                   f" | {r['t_err_mm']:.0f} mm ({r['depth_gt_mm']:.0f} mm) | "
                   f"{r['mspd_px']:.1f} px | {'yes' if r['view_err_deg'] < 15 else 'no'} |")
    return out


def frame_K(bop: Path, split: str) -> dict:
    scene, _ = FRAMES[split]
    return {(scene, im): K for im, K in
            scene_K(bop / split / "test" / f"{scene:06d}").items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/predict_bench")
    ap.add_argument("--checkpoint", default="pretrained")
    ap.add_argument("--bank", help="a rendered template bank of objects 5 and 6")
    ap.add_argument("--bop", default=str(ROOT.parent / "shared" / "data" / "bop_mini"))
    ap.add_argument("--inplane-steps", type=int, default=36)
    ap.add_argument("--level", type=int, default=3, help="icosphere level of the bank")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    from matcher.nets.checkpoint import model_config
    from template_bank import Bank

    out, bop, py = Path(args.out), Path(args.bop), sys.executable
    out.mkdir(parents=True, exist_ok=True)
    size = int(model_config(args.checkpoint)["input_size"])
    bank = Path(args.bank) if args.bank else out / f"lm_bank_{size}_l{args.level}.h5"
    if not bank.exists():
        run([py, ROOT / "scripts" / "render.py", "--models", bop / "lm" / "models", "--obj-ids",
             "5,6", "--preset", "custom", "--level", args.level, "--hemisphere", "upper",
             "--inplane-steps", args.inplane_steps, "--size", size, "--out", bank])
    with Bank(bank) as b:
        sym = {o.obj_id: o.symmetry for o in b.objects}
    from matcher.evaluation.refined import load_models

    models = load_models(bop / "lm" / "models", OBJECTS)
    rows = []
    for pose in ("coarse", "refined"):
        flag = ["--no-refine"] if pose == "coarse" else []
        for split in FRAMES:
            dets = detections(bop, split)
            (out / f"dets_{split}.json").write_text(json.dumps(dets))
            found = {}
            for any_obj in (False, True):
                dest = out / f"pred_{split}_{pose}{'_any' if any_obj else ''}"
                run([py, "-m", "matcher.predict", "--checkpoint", args.checkpoint, "--bank",
                     bank, "--bop", bop / split / "test", "--detections",
                     out / f"dets_{split}.json", "--out", dest, "--overwrite", "--topk", "5",
                     "--quiet", *flag, *(["--any-object", "--no-overlays"] if any_obj else [])])
                poses = json.loads((dest / "poses.json").read_text())
                found[any_obj] = score_instances(poses, dets, sym, models, frame_K(bop, split))
            for r, a in zip(found[False], found[True], strict=True):
                rows.append({**r, "split": split, "pose": pose,
                             "any_object": a["found_obj"] == a["obj_id"]})
    speed = timing(args, bank, bop)
    acc = {pose: sum(r["view_err_deg"] < 15 for r in rows if r["pose"] == pose)
           for pose in ("coarse", "refined")}
    n = len(rows) // 2
    result = {"checkpoint": args.checkpoint, "bank": str(bank), "instances": rows,
              "acc15": {k: f"{v} / {n}" for k, v in acc.items()}, "timing": speed}
    (out / "predict.json").write_text(json.dumps(result, indent=1) + "\n")
    med = speed["median_s"]
    lines = [f"# matcher.predict on bop_mini from 2D boxes ({args.checkpoint})", "",
             f"Bank: `{bank}` (box-cropped at {size} px). Acc15 coarse **{acc['coarse']} / "
             f"{n}**, refined **{acc['refined']} / {n}**.", "",
             *table(rows), "",
             f"One detection on a 640x480 photo ({speed['templates_searched']} templates of the "
             f"object searched), medians of {speed['repeats']}: crop {med['crop_s'] * 1e3:.1f} "
             f"ms, network {med['network_s'] * 1e3:.1f} ms, search {med['search_s'] * 1e3:.1f} "
             f"ms, pose {med['pose_s'] * 1e3:.1f} ms, refinement "
             f"{med.get('refine_s', float('nan')) * 1e3:.1f} ms; with reading the image "
             f"{speed['wall_median_s'] * 1e3:.0f} ms (first call {speed['first_call_s']:.2f} s)."]
    (out / "predict.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
