"""Train the shipped model: ImageNet EfficientNet-Lite0 features + a trained head.

    python scripts/train_pretrained.py --out out/pretrained            # render, train, choose
    python scripts/train_pretrained.py --out out/pretrained --export   # + matcher/pretrained/
    # the second round (more data, grouped batches, fine-tuned stride-16 blocks):
    python scripts/train_pretrained.py --out out/round2 --data all \
        --local lite0-grouped,lite0-ft16-grouped --lrs 1e-3

Three disjoint object sets (``posekit/datasets/training_objects.json`` ``pretrained_split``):

* training: the demo's 20 training objects + pybullet random_urdfs shapes with randomized
  appearance (``datasets/random_urdfs.py``); templates on the level-2 upper hemisphere (71
  views, so positives are accepted within ``max_positive_deg=10``). ``--data first`` (the
  shipped model's): the first 120 objects (ids below 2102), 15 occluded scenes each (scene
  seed 10); ``--data all`` adds 99 shapes (2102-2201, 20 scenes each) and 15 more scenes per
  first object (seed 11): 219 objects, 4,932 pairs instead of 1,586;
* validation: the demo's 3 validation objects + 8 random_urdfs shapes, 301 templates (the
  LINEMOD set) and 20 scenes each: the network variant, learning rate and checkpoint are
  chosen on them;
* test: the demo's test objects; scored once by ``benchmarks/pretrained.py``, never here.

Network variants (``LOCAL``; ``--local`` picks some): ``lite0`` with random batches (the
paper's; the shipped model), ``lite0-grouped`` with object-grouped batches (``batch_objects``,
a deviation: ``matcher.training.sampler``) and ``lite0-ft16-grouped`` (the stride-16 blocks
fine-tuned too).

Every stage is a command a user can run alone, printed as it starts and skipped when its output
exists, so an interrupted run resumes. Training is cheap on 2 CPU cores because the ImageNet
trunk (or its stride-8 part) is frozen and its outputs are cached (``trunk_cache_gb``; two
augmented versions of each query, ``augment_versions=2``): the trunk runs once per distinct
image, then only what learns costs time. ``--export`` copies the chosen ``DIR/best`` to
``matcher/pretrained/<name>/`` (``model.safetensors`` + ``config.json``; ``MODEL_CARD.md`` is
written by hand from the measured tables).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from training_comparison import ids, select  # scripts/ is on sys.path when run

from matcher.stages import Stages
from posekit.datasets import load_json

ROOT = Path(__file__).resolve().parents[1]
SPLIT = load_json("training_objects.json")["pretrained_split"]
SIZE = "224"


ADDED_FROM = 2102  # training objects with ids from here on were added for the second round
# --data: the training banks. "first": the shipped model's (120 objects, 15 scenes each);
# "all": + 99 added objects (20 scenes each) + 15 more scenes per first object (seed 11)
# "wbmix": the first banks + the same objects' scenes by Blender's Workbench engine (scene
# seed 12), so the head sees a renderer other than the templates' Cycles
DATA = {"first": ("templates_train", "queries_train"),
        "all": ("templates_train", "templates_train_added", "queries_train",
                "queries_train_added", "queries_train_more"),
        "wbmix": ("templates_train", "queries_train", "queries_train_wb")}
# name -> (model, extra training keys): the local variants, all chosen among on validation
LOCAL = {"lite0": ("lite0", []),
         "lite0-grouped": ("lite0", ["batch_objects=8"]),
         # 4x slower per pair (the stride-16 blocks learn): fewer epochs, the validation
         # Acc15 of the frozen-trunk runs peaks by epoch 5
         "lite0-ft16-grouped": ("lite0-ft16", ["batch_objects=8", "epochs=6"]),
         # the frozen stride-8 and block-7 features kept beside the learned head (120 + 16
         # channels, learned weights): a head that cannot lose what the trunk knows
         "lite0-res": ("lite0-res", ["feature_dim=136"])}


def render_stages(args, out: Path, jobs: Stages) -> dict:
    py, render = sys.executable, ROOT / "scripts" / "render.py"
    common = ["--models", "training:all", "--size", SIZE, "--quiet"]
    names = ("templates_val", "queries_val", "templates_train", "queries_train",
             "templates_train_added", "queries_train_added", "queries_train_more",
             "queries_train_wb")
    f = {k: out / f"{k}.h5" for k in names}
    val = ids(SPLIT["val"])
    first = ids(o for o in SPLIT["train"] if o < ADDED_FROM)
    added = ids(o for o in SPLIT["train"] if o >= ADDED_FROM)
    level2 = ["--preset", "custom", "--level", "2", "--hemisphere", "upper"]
    scenes = ["--mode", "queries", "--num-queries"]
    if not args.val_bank:  # the in-family validation set, unless another is given
        jobs.run("templates of the validation objects (301 views)",
                 [py, render, *common, "--obj-ids", val, "--preset", "lm", "--resume", "--out",
                  f["templates_val"]], f["templates_val"])
        jobs.run("validation scenes (occluded)",
                 [py, render, *common, "--obj-ids", val, *scenes, args.val_queries, "--scene-seed",
                  "2", "--set-query", "photo_pool=val", "--resume", "--out", f["queries_val"]],
                 f["queries_val"])
    for key, objs, title in (("templates_train", first, "the first training objects"),
                             ("templates_train_added", added, "the added training objects")):
        if key in DATA[args.data]:
            jobs.run(f"templates of {title} (level 2, 71 views)",
                     [py, render, *common, "--obj-ids", objs, *level2, "--resume", "--out",
                      f[key]], f[key])
    for key, objs, n, seed, engine in (
            ("queries_train", first, args.train_queries, "10", []),
            ("queries_train_added", added, args.added_queries, "10", []),
            ("queries_train_more", first, args.train_queries, "11", []),
            ("queries_train_wb", first, args.wb_queries, "12", ["--engine", "workbench"])):
        if key in DATA[args.data]:
            jobs.run(f"training scenes ({key}, occluded)",
                     [py, render, *common, "--obj-ids", objs, *scenes, n, "--scene-seed", seed,
                      *engine, "--resume", "--out", f[key]], f[key])
    return f


def train_stages(args, out: Path, f: dict, jobs: Stages) -> dict:
    """The local variants and the global network (lite0-global) for every lr; the frozen
    features (lite0-raw) and the untrained head as the floors. Returns name -> run folders."""
    used = DATA[args.data]
    val_t, val_q = [f["templates_val"]], [f["queries_val"]]
    if args.val_bank:  # another validation set (e.g. the out-of-family objects)
        val_t, val_q = [args.val_bank], args.val_query_banks.split(",")
    train = [sys.executable, "-m", "matcher.train", "--templates",
             *(f[k] for k in used if k.startswith("templates")), "--val-templates", *val_t,
             "--queries", *(f[k] for k in used if k.startswith("queries")),
             "--val-queries", *val_q]
    fit = ["batch_size=64", "warmup_iters=20", "augment=true", "augment_versions=2",
           "trunk_cache_gb=12", "amp=true", "max_positive_deg=10", "seed=0",
           "tensorboard=false", "progress=false"]
    # one cache file per frozen trunk (lite0 and lite0-global share theirs)
    suffix = {"lite0": "", "lite0-global": "", "lite0-raw": "_s8", "lite0-ft16": "_ft16",
              "lite0-res": "_res"}
    cache = {m: f"trunk_cache_file={out}/trunk_cache{x}.safetensors" for m, x in suffix.items()}
    plan = [("local", name, *LOCAL[name], lr) for name in args.local.split(",")
            for lr in args.lrs.split(",")]
    plan += [("global", "global", "lite0-global", [], lr)
             for lr in args.global_lrs.split(",") if lr]
    runs: dict = {}
    for kind, name, model, extra, lr in plan:
        run = out / f"run_{name}_lr{lr}"
        jobs.run(f"train {name} ({model}), lr {lr}",
                 [*train, "--out", run, f"model={model}", f"epochs={args.epochs}", f"lr={lr}",
                  *fit, *extra, cache[model]], run / "model.safetensors")
        runs.setdefault(kind, []).append(run)
    for name, model in (("raw", "lite0-raw"), ("untrained", "lite0")):
        run = out / f"run_{name}"
        jobs.run(f"{model} untrained (validation floor)",
                 [*train, "--out", run, f"model={model}", "epochs=0", *fit, cache[model]],
                 run / "best" / "config.json")
        runs[name] = [run]
    return runs


def export(chosen: dict, name: str) -> Path:
    """Copy the chosen local checkpoint (weights + config) into the package."""
    src = Path(chosen["local"]["checkpoint"])
    dst = ROOT / "matcher" / "pretrained" / name
    dst.mkdir(parents=True, exist_ok=True)
    for f in ("model.safetensors", "config.json"):
        shutil.copy2(src / f, dst / f)
    return dst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/pretrained")
    ap.add_argument("--train-queries", default="15",
                    help="scenes per first training object and scene seed (10 and 11)")
    ap.add_argument("--added-queries", default="20", help="scenes per added training object")
    ap.add_argument("--val-queries", default="20", help="scenes per validation object")
    ap.add_argument("--wb-queries", default="10",
                    help="Workbench scenes per first training object (--data wbmix)")
    ap.add_argument("--val-bank", metavar="BANK.h5",
                    help="choose on this validation bank instead of the in-family one "
                         "(with --val-query-banks), e.g. out/unseen/val/t_lm.h5")
    ap.add_argument("--val-query-banks", metavar="A.h5,B.h5",
                    help="the query banks searched against --val-bank (comma-separated)")
    ap.add_argument("--epochs", default="15")
    ap.add_argument("--data", default="first", choices=sorted(DATA),
                    help="training banks: first (the shipped model's) or all (second round)")
    ap.add_argument("--local", default="lite0",
                    help=f"local variants to train (val picks): {', '.join(LOCAL)}")
    ap.add_argument("--lrs", default="1e-3,3e-3", help="learning rates of the local variants")
    ap.add_argument("--global-lrs", default="1e-3",
                    help="learning rates of lite0-global ('' for none)")
    ap.add_argument("--export", metavar="NAME", nargs="?", const="lite0-occlusion",
                    help="copy the chosen local checkpoint to matcher/pretrained/NAME")
    args = ap.parse_args(argv)
    if bool(args.val_bank) != bool(args.val_query_banks):
        ap.error("--val-bank and --val-query-banks go together")
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    jobs = Stages(ROOT, log_file=out / "pipeline_log.json")  # written after every stage
    t0 = time.perf_counter()
    f = render_stages(args, out, jobs)
    chosen = select(train_stages(args, out, f, jobs), out)
    for name, c in chosen.items():
        print(f"{name}: {c['checkpoint']} (lr {c['lr']}, epoch {c['epoch']}, validation Acc15 "
              f"{100 * c['val_acc15']:.1f} %)")
    if args.export:
        print(f"exported: {export(chosen, args.export)}")
    total = time.perf_counter() - t0
    print(f"finished in {total / 60:.1f} min; choices: {out / 'selection.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
