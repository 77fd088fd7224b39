"""Train the shipped model (issue 14): ImageNet EfficientNet-Lite0 features + a trained 1x1 head.

    python scripts/train_pretrained.py --out out/pretrained            # render, train, choose
    python scripts/train_pretrained.py --out out/pretrained --export   # + matcher/pretrained/

Three disjoint object sets (``datasets/training_objects.json`` ``pretrained_split``):

* training: the demo's 20 training objects + 100 pybullet random_urdfs shapes with randomized
  appearance (``datasets/random_urdfs.py``); templates on the level-2 upper hemisphere (71
  views, so positives are accepted within ``max_positive_deg=10``), 15 occluded scenes each;
* validation: the demo's 3 validation objects + 8 random_urdfs shapes, 301 templates (the
  LINEMOD set) and 20 scenes each: the learning rate and the checkpoint are chosen on them;
* test: the demo's test objects; scored once by ``benchmarks/pretrained.py``, never here.

Every stage is a command a user can run alone, printed as it starts and skipped when its output
exists, so an interrupted run resumes. Training is cheap on 2 CPU cores because the ImageNet
trunk is frozen and its outputs are cached (``trunk_cache_gb``; two augmented versions of each
query, ``augment_versions=2``): the trunk runs once per distinct image, then only the head
learns. ``--export`` copies the chosen ``DIR/best`` to ``matcher/pretrained/<name>/``
(``model.safetensors`` + ``config.json``; ``MODEL_CARD.md`` is written by hand from the
measured tables).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from demo import ids, select, stage  # scripts/ is on sys.path when this file runs

ROOT = Path(__file__).resolve().parents[1]
SPLIT = json.loads((ROOT / "datasets" / "training_objects.json").read_text())["pretrained_split"]
SIZE = "224"


def render_stages(args, out: Path, log: list) -> dict:
    py, render = sys.executable, ROOT / "scripts" / "render.py"
    common = ["--models", "training:all", "--size", SIZE, "--quiet"]
    f = {k: out / f"{k}.h5" for k in ("templates_val", "queries_val", "templates_train",
                                      "queries_train")}
    val, train = ids(SPLIT["val"]), ids(SPLIT["train"])
    stage("templates of the validation objects (301 views)",
          [py, render, *common, "--obj-ids", val, "--preset", "lm", "--resume", "--out",
           f["templates_val"]], f["templates_val"], log)
    stage("validation scenes (occluded)",
          [py, render, *common, "--obj-ids", val, "--mode", "queries", "--num-queries",
           args.val_queries, "--scene-seed", "2", "--set-query", "photo_pool=val", "--resume",
           "--out", f["queries_val"]], f["queries_val"], log)
    stage("templates of the training objects (level 2, 71 views)",
          [py, render, *common, "--obj-ids", train, "--preset", "custom", "--level", "2",
           "--hemisphere", "upper", "--resume", "--out", f["templates_train"]],
          f["templates_train"], log)
    stage("training scenes (occluded)",
          [py, render, *common, "--obj-ids", train, "--mode", "queries", "--num-queries",
           args.train_queries, "--scene-seed", "10", "--resume", "--out", f["queries_train"]],
          f["queries_train"], log)
    return f


def train_stages(args, out: Path, f: dict, log: list) -> dict:
    """Local (lite0) and global (lite0-global) runs for every lr; the frozen features
    (lite0-raw) and the untrained head as the floors. Returns name -> run folders."""
    train = [sys.executable, "-m", "matcher.train", "--templates", f["templates_train"],
             "--val-templates", f["templates_val"], "--queries", f["queries_train"],
             "--val-queries", f["queries_val"]]
    fit = ["batch_size=64", "warmup_iters=20", "augment=true", "augment_versions=2",
           "trunk_cache_gb=6", "amp=true", "max_positive_deg=10", "seed=0",
           "tensorboard=false", "progress=false"]
    # one cache file per trunk (lite0 and lite0-global share theirs; lite0-raw stops at /8)
    cache = {m: f"trunk_cache_file={out}/trunk_cache{'_s8' if m == 'lite0-raw' else ''}"
                f".safetensors" for m in ("lite0", "lite0-global", "lite0-raw")}
    runs: dict = {}
    for name, model, lrs in (("local", "lite0", args.lrs), ("global", "lite0-global",
                                                             args.global_lrs)):
        for lr in lrs.split(","):
            run = out / f"run_{name}_lr{lr}"
            stage(f"train {model}, lr {lr}", [*train, "--out", run, f"model={model}",
                                              f"epochs={args.epochs}", f"lr={lr}", *fit,
                                              cache[model]], run / "model.safetensors", log)
            runs.setdefault(name, []).append(run)
    for name, model in (("raw", "lite0-raw"), ("untrained", "lite0")):
        run = out / f"run_{name}"
        stage(f"{model} untrained (validation floor)",
              [*train, "--out", run, f"model={model}", "epochs=0", *fit, cache[model]],
              run / "best" / "config.json", log)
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
    ap.add_argument("--train-queries", default="15", help="scenes per training object")
    ap.add_argument("--val-queries", default="20", help="scenes per validation object")
    ap.add_argument("--epochs", default="15")
    ap.add_argument("--lrs", default="1e-3,3e-3", help="learning rates of lite0 (val picks)")
    ap.add_argument("--global-lrs", default="1e-3", help="learning rates of lite0-global")
    ap.add_argument("--export", metavar="NAME", nargs="?", const="lite0-occlusion",
                    help="copy the chosen local checkpoint to matcher/pretrained/NAME")
    args = ap.parse_args(argv)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    log: list = []
    t0 = time.perf_counter()
    f = render_stages(args, out, log)
    chosen = select(train_stages(args, out, f, log), out)
    for name, c in chosen.items():
        print(f"{name}: {c['checkpoint']} (lr {c['lr']}, epoch {c['epoch']}, validation Acc15 "
              f"{100 * c['val_acc15']:.1f} %)")
    if args.export:
        print(f"exported: {export(chosen, args.export)}")
    total = time.perf_counter() - t0
    (out / "pipeline_log.json").write_text(json.dumps({"stages": log, "seconds": total},
                                                      indent=1) + "\n")
    print(f"finished in {total / 60:.1f} min; choices: {out / 'selection.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
