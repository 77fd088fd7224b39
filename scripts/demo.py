"""The product end to end on an embedded default, in one command (minutes on 2 CPU cores).

    python scripts/demo.py --out out/demo [--bop ../shared/data/bop_mini]

Nothing is downloaded. Every stage is a command a user can run alone (printed as it starts); a
finished stage is skipped when the job runs again, so an interrupted job resumes.

1. **Real photographs from their boxes.** Templates of the LINEMOD can and cat (``--bop``: the
   BOP sample's CAD models; 71 upper-hemisphere views x ``--inplane-steps`` in-plane angles at
   224 px, Cycles; 12 by default, 30 deg apart, which the refinement bridges: a product bank
   takes 36, ``docs/prediction.md``, at 3x the time),
   then ``matcher.predict`` with the shipped model on the LINEMOD cat frames and the
   Occlusion-LINEMOD frame (can + cat) from their ground-truth boxes, coarse and refined; the
   poses are scored against the ground truth (Acc15, MSPD) and drawn on the photos. Skipped,
   with a line, when the BOP sample is absent.
2. **Objects never seen in training, occluded.** The three test objects of
   ``posekit/datasets/training_objects.json``'s ``demo_split`` (L-block, dumbbell, bunny): 71
   upper-hemisphere templates each at 224 px (the LINEMOD protocol's 301 take 4x the render
   time) and ``--queries`` occluded scenes each (held-out backgrounds), scored
   by ``matcher.eval`` with the ablations, for the shipped model and its frozen trunk (no head:
   ImageNet blocks 4 + 7, delta 0.1, the baseline chosen on the out-of-family validation
   objects, ``scripts/export_frozen.py``).
3. **A short training run.** ``python -m matcher.train`` of the Base network at 64 px on
   ``--train-objects``, validated every epoch on the validation objects of ``demo_split``: the
   design (render, train, validate) runs; its figure is a smoke figure of a few minutes of
   CPU training, not a model (``scripts/training_comparison.py`` is the full comparison).
4. **The report**: ``OUT/report.md`` and the self-contained ``OUT/report.html`` (the overlays
   and the headline table first).

Exit codes: 0 done; 2 when the render extra (bpy) or the train extra (torch) is missing or
Blender does not start (one line naming it and the install command; nothing written); 1 when a
stage fails (the line names it; rerunning resumes).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from matcher.stages import Stages
from posekit.datasets import load_json

ROOT = Path(__file__).resolve().parents[1]

SPLIT = load_json("training_objects.json")["demo_split"]
PHOTOS = {"lm": (6, [0, 32, 500]), "lmo": (2, [3])}  # split: (scene, image ids)
PHOTO_OBJECTS = (5, 6)  # the can and the cat: bop_mini's objects with CAD models
FROZEN = ("lite0-raw7", "0.1")  # the frozen-trunk baseline and its delta (validation's choice)
ME = "demo"


def ids(objs) -> str:
    return ",".join(str(o) for o in objs)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/demo", help="working and report folder")
    ap.add_argument("--bop", default=str(ROOT.parent / "shared" / "data" / "bop_mini"),
                    help="BOP sample with the LINEMOD (lm) and Occlusion-LINEMOD (lmo) frames")
    ap.add_argument("--queries", type=int, default=20, help="occluded scenes per unseen object")
    ap.add_argument("--inplane-steps", type=int, default=12,
                    help="in-plane angles per view of the photographs' bank (box crops)")
    ap.add_argument("--epochs", type=int, default=30, help="epochs of the short training run")
    ap.add_argument("--train-objects", default=ids(SPLIT["train"][:6]))
    ap.add_argument("--train-queries", type=int, default=30, help="scenes per training object")
    ap.add_argument("--val-queries", type=int, default=25, help="scenes per validation object")
    args = ap.parse_args(argv)
    train = set(map(int, args.train_objects.split(",")))
    if train & (set(SPLIT["val"]) | set(SPLIT["test"])):
        ap.error("--train-objects: must not include validation or test objects "
                 f"({ids(SPLIT['val'])}; {ids(SPLIT['test'])})")
    if min(args.queries, args.epochs, args.inplane_steps, args.train_queries,
           args.val_queries) < 1:
        ap.error("--queries, --epochs, --inplane-steps, --train-queries and --val-queries must "
                 "be >= 1")
    return args


def preflight() -> str | None:
    """What is missing to run the job, as one line with the install command; None when ready.
    bpy is imported in a child process: a broken Blender must not take this one down."""
    import importlib.util

    install = f"{sys.executable} -m pip install -e \".[render,queries,train]\""
    if importlib.util.find_spec("torch") is None:
        return f"{ME}: needs torch (the train extra): {install}"
    probe = subprocess.run([sys.executable, "-c", "import bpy; print(bpy.app.version_string)"],
                           capture_output=True, text=True, timeout=300)
    if probe.returncode == 0:
        return None
    if "No module named 'bpy'" in probe.stderr:
        return f"{ME}: needs Blender's bpy module (the render extra): {install}"
    last = (probe.stderr.strip().splitlines() or ["no output"])[-1]
    return (f"{ME}: Blender's bpy does not start ({last}); reinstall it: {sys.executable} -m pip "
            f"install --force-reinstall \"bpy>=5.0,<5.1\"")


# ------------------------------------------------------------------ 1. real photographs
def photo_stages(jobs: Stages, args, out: Path) -> list[dict] | None:
    from matcher.evaluation.instances import gt_detections, scene_K, score_instances
    from matcher.evaluation.refined import load_models

    bop = Path(args.bop)
    if not (bop / "lm" / "models" / "models_info.json").is_file():
        print(f"\n== real photographs: skipped ({bop} holds no BOP sample; --bop DIR)")
        return None
    d, py = out / "photos", sys.executable
    d.mkdir(exist_ok=True)
    bank = d / "bank_can_cat.h5"
    jobs.run("templates of the LINEMOD can and cat (CAD models), 224 px",
             [py, ROOT / "scripts" / "render.py", "--models", bop / "lm" / "models", "--obj-ids",
              ids(PHOTO_OBJECTS), "--preset", "custom", "--level", "2", "--hemisphere", "upper",
              "--inplane-steps", args.inplane_steps, "--size", "224", "--quiet", "--out", bank],
             bank)
    from template_bank import Bank

    with Bank(bank) as b:
        symmetry = {o.obj_id: o.symmetry for o in b.objects}
    models = load_models(bop / "lm" / "models", PHOTO_OBJECTS)
    rows = []
    for split, (scene, images) in PHOTOS.items():
        folder = bop / split / "test" / f"{scene:06d}"
        dets = gt_detections(folder, images, PHOTO_OBJECTS)
        (d / f"boxes_{split}.json").write_text(json.dumps(dets))
        K = {(scene, im): k for im, k in scene_K(folder).items()}
        for pose, flag in (("coarse", ["--no-refine", "--no-overlays"]), ("refined", [])):
            dest = d / f"{split}_{pose}"
            jobs.run(f"poses on the {split} photographs from their boxes ({pose})",
                     [py, "-m", "matcher.predict", "--checkpoint", "pretrained", "--bank", bank,
                      "--bop", bop / split / "test", "--detections", d / f"boxes_{split}.json",
                      "--quiet", *flag, "--out", dest], dest / "poses.json")
            poses = json.loads((dest / "poses.json").read_text())
            for r in score_instances(poses, dets, symmetry, models, K):
                rows.append({**r, "split": split, "pose": pose,
                             "overlay": str(dest / "overlays" / f"{scene:06d}_"
                                                               f"{r['im_id']:06d}.png")})
    return rows


# ------------------------------------------------------------------ 2. unseen objects
def unseen_stages(jobs: Stages, args, out: Path) -> dict:
    py, render = sys.executable, ROOT / "scripts" / "render.py"
    d = out / "unseen"
    d.mkdir(exist_ok=True)
    common = ["--models", "training:all", "--size", "224", "--obj-ids", ids(SPLIT["test"]),
              "--quiet"]
    bank, queries = d / "templates.h5", d / "queries.h5"
    jobs.run("templates of three objects never seen in training, 224 px",
             [py, render, *common, "--preset", "custom", "--level", "2", "--hemisphere",
              "upper", "--out", bank], bank)
    jobs.run("occluded scenes of those objects (held-out backgrounds)",
             [py, render, *common, "--mode", "queries", "--num-queries", args.queries,
              "--scene-seed", "1", "--test-set", "--out", queries], queries)
    frozen = d / "frozen_trunk"
    jobs.run("the frozen trunk as a checkpoint (no head, nothing trained)",
             [py, ROOT / "scripts" / "export_frozen.py", "--model", FROZEN[0], "--delta",
              FROZEN[1], "--out", frozen], frozen / "config.json")
    reports = {}
    for name, ckpt, label in (("shipped", "pretrained", "shipped (lite0-occlusion)"),
                              ("frozen", frozen, f"frozen trunk ({FROZEN[0]})")):
        rep = d / f"report_{name}"
        jobs.run(f"evaluate the {label} with the ablations",
                 [py, "-m", "matcher.eval", "--bank", bank, "--queries", queries, "--objects",
                  ids(SPLIT["test"]), "--checkpoint", ckpt, "--label", label, "--ablations",
                  "--reindex", "--out", rep], rep / "metrics.json")
        reports[name] = rep
    return reports


# ------------------------------------------------------------------ 3. a short training run
def training_stages(jobs: Stages, args, out: Path) -> Path:
    py, render = sys.executable, ROOT / "scripts" / "render.py"
    d = out / "training"
    d.mkdir(exist_ok=True)
    common = ["--models", "training:all", "--size", "64", "--quiet"]
    views = ["--preset", "custom", "--level", "2", "--hemisphere", "upper"]
    f = {}
    for name, objs, n, extra in (("train", args.train_objects, args.train_queries, []),
                                 ("val", ids(SPLIT["val"]), args.val_queries,
                                  ["--set-query", "photo_pool=val"])):
        f[f"t_{name}"], f[f"q_{name}"] = d / f"templates_{name}.h5", d / f"queries_{name}.h5"
        jobs.run(f"templates of the {name} objects, 64 px",
                 [py, render, *common, *views, "--obj-ids", objs, "--out", f[f"t_{name}"]],
                 f[f"t_{name}"])
        jobs.run(f"{name} scenes (occluded), 64 px",
                 [py, render, *common, "--mode", "queries", "--obj-ids", objs, "--num-queries",
                  n, "--scene-seed", "0" if name == "train" else "2", *extra, "--out",
                  f[f"q_{name}"]], f[f"q_{name}"])
    run = d / "run"
    jobs.run(f"train the Base network for {args.epochs} epochs, validated every epoch",
             [py, "-m", "matcher.train", "--templates", f["t_train"], "--val-templates",
              f["t_val"], "--queries", f["q_train"], "--val-queries", f["q_val"], "--out", run,
              "model=base", f"epochs={args.epochs}", "lr=1e-2", "batch_size=32",
              "warmup_iters=10", "augment=true", "seed=0", "tensorboard=false",
              # level-2 templates are about 15 deg apart: a query's nearest is within ~8 deg
              "max_positive_deg=10"],
             run / "model.safetensors")
    return run


def main(argv=None) -> int:
    args = parse_args(argv)
    missing = preflight()
    if missing:
        print(missing, file=sys.stderr)
        return 2
    from demo_report import write_report  # noqa: PLC0415 (scripts/: beside this file)

    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    jobs = Stages(ROOT, "scripts/demo.py", log_file=out / "demo_log.json")
    t0 = time.perf_counter()
    photos = photo_stages(jobs, args, out)
    reports = unseen_stages(jobs, args, out)
    run = training_stages(jobs, args, out)
    md, page = write_report(out, photos, reports, run, jobs.log, jobs.seconds, args)
    now = (time.perf_counter() - t0) / 60
    print(f"\ndemo finished: {jobs.seconds / 60:.1f} min of stages ({now:.1f} min in this run); "
          f"report: {md} and {page}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
