"""The full training comparison: local, global and untrained networks, two learning rates, every
choice on validation objects, test objects scored once (about 35 minutes on 2 CPU cores).

    python scripts/training_comparison.py --out out/compare

Nothing is downloaded: the objects are the project's own
(``posekit/datasets/training_objects.json``:
procedural textured shapes, Blender's Suzanne and meshes inside the pybullet wheel), in three
disjoint sets (the file's ``demo_split``):

* 20 training objects: the only objects of training pairs;
* 3 validation objects (1300 teddy, 1301 and 1302 random pybullet shapes): every choice is made
  on them, here the learning rate of each network and which checkpoint (best validation Acc15);
* 3 test objects (1008 L-block, 1009 dumbbell, 1201 bunny): scored once, at the end.

Their scenes are kept apart too: training scenes never show the test shapes as distractors, and
training / validation / test scenes take their backgrounds from disjoint photo pools
(``blender_templates.queries.config``). Deviation from the paper: a learning-rate sweep of two
values (``--lrs``) instead of the paper's fixed 1e-2 for Base (chosen on the validation objects).

Stages (each a command a user can run alone; printed as it starts; a finished stage is skipped
when the comparison is run again, so an interrupted one resumes):

1. template banks of the three sets (Cycles, 64 px, the LINEMOD set of 301 views per object);
2. occluded query scenes of the three sets (training data, validation scenes, the test set);
3. train the Base network with local features (InfoNCE, Sim) and the global baseline, each for
   every learning rate of ``--lrs``, validated every epoch on the validation objects; the
   untrained network's validation as the floor;
4. choose each network's run and checkpoint on the validation objects (``selection.json``);
5. evaluate the chosen networks and the untrained one on the test objects, once; write the
   report ``OUT/report/report.md`` and the summary ``OUT/summary.md`` (docs/training.md's
   table);
6. the shipped model (``--checkpoint pretrained``: ImageNet EfficientNet-Lite0 + a head trained
   on 120 objects, ``matcher/pretrained/``) on the same test objects, rendered at its 224 px
   (``OUT/report_pretrained``), beside the quick training in the summary (``--no-pretrained``
   skips it).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from matcher.stages import Stages
from posekit.datasets import load_json

ROOT = Path(__file__).resolve().parents[1]
SPLIT = load_json("training_objects.json")["demo_split"]
SIZE = "64"
NETWORKS = (("local", "base"), ("global", "base-global"))


def ids(objs) -> str:
    return ",".join(str(o) for o in objs)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/compare", help="working and report folder")
    ap.add_argument("--train-queries", type=int, default=50, help="scenes per training object")
    ap.add_argument("--val-queries", type=int, default=40, help="scenes per validation object")
    ap.add_argument("--test-queries", type=int, default=40, help="scenes per test object")
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--lrs", default="1e-3,1e-2", help="learning rates tried (validation picks)")
    ap.add_argument("--train-objects", default=ids(SPLIT["train"]))
    ap.add_argument("--val-objects", default=ids(SPLIT["val"]))
    ap.add_argument("--test-objects", default=ids(SPLIT["test"]))
    ap.add_argument("--no-pretrained", action="store_true",
                    help="skip stage 6 (the shipped model on the test objects at 224 px)")
    ap.add_argument("--level", type=int, help="icosphere level of the templates (upper "
                                              "hemisphere; default: the lm preset, level 3)")
    args = ap.parse_args(argv)
    sets = [set(map(int, s.split(","))) for s in (args.train_objects, args.val_objects,
                                                   args.test_objects)]
    if sets[0] & sets[1] or sets[0] & sets[2] or sets[1] & sets[2]:
        ap.error("--train-objects, --val-objects and --test-objects must be disjoint")
    return args


def render_stages(args, out: Path, jobs: Stages) -> dict:
    py, render = sys.executable, ROOT / "scripts" / "render.py"
    common = ["--models", "training:all", "--size", SIZE]
    views = (["--preset", "lm"] if args.level is None else
             ["--preset", "custom", "--level", str(args.level), "--hemisphere", "upper"])
    f = {}
    for name, objs in (("train", args.train_objects), ("val", args.val_objects),
                       ("test", args.test_objects)):
        f[f"t_{name}"] = out / f"templates_{name}.h5"
        jobs.run(f"templates of the {name} objects", [py, render, *common, "--obj-ids", objs,
                                                      *views, "--out", f[f"t_{name}"]],
                 f[f"t_{name}"])
    scenes = (("train", args.train_objects, args.train_queries, "0", []),
              ("val", args.val_objects, args.val_queries, "2",
               ["--set-query", "photo_pool=val"]),
              ("test", args.test_objects, args.test_queries, "1", ["--test-set"]))
    for name, objs, n, seed, extra in scenes:
        f[f"q_{name}"] = out / f"queries_{name}.h5"
        jobs.run(f"{name} query scenes (occluded)", [py, render, *common, "--mode", "queries",
                                                     "--obj-ids", objs, "--num-queries", n,
                                                     "--scene-seed", seed, *extra, "--out",
                                                     f[f"q_{name}"]], f[f"q_{name}"])
    return f


def train_stages(args, out: Path, f: dict, jobs: Stages) -> dict:
    """Every (network, lr) run, plus the untrained network (epochs=0: its DIR/best is the
    validation of the random weights). Returns name -> run folders."""
    py = sys.executable
    train = [py, "-m", "matcher.train", "--templates", f["t_train"], "--val-templates",
             f["t_val"], "--queries", f["q_train"], "--val-queries", f["q_val"]]
    fit = ["batch_size=64", "warmup_iters=50", "augment=true", "seed=0", "tensorboard=false"]
    runs: dict = {}
    for name, model in NETWORKS:
        for lr in args.lrs.split(","):
            run = out / f"run_{name}_lr{lr}"
            jobs.run(f"train {model} ({name} features), lr {lr}",
                     [*train, "--out", run, f"model={model}", f"epochs={args.epochs}", f"lr={lr}",
                      *fit], run / "model.safetensors")
            runs.setdefault(name, []).append(run)
    run = out / "run_untrained"
    jobs.run("untrained base network (validation floor)",
             [*train, "--out", run, "model=base", "epochs=0", *fit], run / "best" / "config.json")
    runs["untrained"] = [run]
    return runs


def select(runs: dict, out: Path) -> dict:
    """Per network, the run and checkpoint (DIR/best) of the highest validation Acc15."""
    chosen = {}
    for name, dirs in runs.items():
        tried = []
        for d in dirs:
            best = json.loads((d / "best" / "config.json").read_text())
            tried.append({"run": str(d), "lr": best["train"]["lr"], "epoch": best["epoch"],
                          "val_acc15": best["val_acc15"]})
        top = max(tried, key=lambda x: x["val_acc15"])  # first of equals: the smaller lr
        chosen[name] = {**top, "checkpoint": str(Path(top["run"]) / "best"), "tried": tried}
    (out / "selection.json").write_text(json.dumps(chosen, indent=1) + "\n")
    return chosen


def eval_stages(args, out: Path, f: dict, chosen: dict, jobs: Stages) -> None:
    py = sys.executable
    # --reindex: every checkpoint evaluates the same bank, whose /features hold one at a time
    ev = [py, "-m", "matcher.eval", "--bank", f["t_test"], "--queries", f["q_test"], "--objects",
          args.test_objects, "--reindex"]
    runs = (("global", "global (base-global)", [], out / "report_global"),
            ("untrained", "untrained (base)", [], out / "report_untrained"),
            ("local", "local (base)", ["--ablations"], out / "report"))
    for name, label, extra, rep in runs:
        jobs.run(f"test: evaluate {label}", [*ev, "--checkpoint", chosen[name]["checkpoint"],
                                             "--label", label, *extra, "--out", rep],
                 rep / "metrics.json")
    jobs.run("local vs global comparison", [py, "-m", "matcher.compare", out / "report" /
                                            "metrics.json", out / "report_global" / "metrics.json",
                                            "--append-to", out / "report" / "report.md"],
             out / "report" / "comparison.md")


def pretrained_stages(args, out: Path, jobs: Stages) -> bool:
    """Stage 6: the test objects at 224 px and the shipped model's evaluation on them."""
    from matcher.nets.checkpoint import DEFAULT_PRETRAINED, shipped_checkpoints

    if args.no_pretrained or DEFAULT_PRETRAINED not in shipped_checkpoints():
        return False
    py, render = sys.executable, ROOT / "scripts" / "render.py"
    common = ["--models", "training:all", "--size", "224", "--obj-ids", args.test_objects]
    bank, queries = out / "templates_test_224.h5", out / "queries_test_224.h5"
    views = (["--preset", "lm"] if args.level is None else
             ["--preset", "custom", "--level", str(args.level), "--hemisphere", "upper"])
    jobs.run("templates of the test objects, 224 px",
             [py, render, *common, *views, "--out", bank],
             bank)
    jobs.run("test query scenes, 224 px (occluded)",
             [py, render, *common, "--mode", "queries", "--num-queries", args.test_queries,
              "--scene-seed", "1", "--test-set", "--out", queries], queries)
    rep = out / "report_pretrained"
    jobs.run("test: evaluate the shipped model (pretrained)",
             [py, "-m", "matcher.eval", "--bank", bank, "--queries", queries, "--objects",
              args.test_objects, "--checkpoint", "pretrained", "--label", "shipped (lite0)",
              "--out", rep], rep / "metrics.json")
    return True


def summary(out: Path, chosen: dict, args) -> str:
    """The summary table (docs/training.md): test numbers with their standard errors,
    validation beside them."""
    lines = ["| network (variant) | chosen on validation | validation Acc15 | test Acc15 | "
             "test recognition | test queries |", "|---|---|---|---|---|---|"]
    chosen = {**chosen, "pretrained": {"val_acc15": None}}
    for name, rep in (("local", "report"), ("global", "report_global"),
                      ("untrained", "report_untrained"), ("pretrained", "report_pretrained")):
        if not (out / rep / "metrics.json").is_file():
            continue  # no stage 6
        m = json.loads((out / rep / "metrics.json").read_text())
        c = chosen[name]
        # the local report holds the ablations; the global and untrained ones one variant
        for variant, s in next(iter(m["sets"].values()))["variants"].items():
            r = s["recognition"]
            val = "-" if c["val_acc15"] is None else f"{100 * c['val_acc15']:.1f} %"
            how = ("shipped (its MODEL_CARD.md), 224 px" if name == "pretrained" else
                   f"lr {c['lr']}, epoch {c['epoch']}")
            lines.append(f"| {m['method']} ({variant}) | {how} | "
                         f"{val} | {100 * s['acc15']:.1f} +- "
                         f"{100 * s['acc15_se']:.1f} % | {100 * r['overall']:.1f} +- "
                         f"{100 * s['recognition_se']:.1f} % | {s['queries']} |")
    head = (f"Test objects {args.test_objects} (scored once), search over their templates; "
            f"validation objects {args.val_objects}; training objects {args.train_objects}. "
            f"+- one binomial standard error; differences smaller than about two of them are "
            f"noise.\n\n")
    text = head + "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    return text


def main(argv=None) -> int:
    args = parse_args(argv)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    jobs = Stages(ROOT, log_file=out / "comparison_log.json")  # written after every stage
    t0 = time.perf_counter()
    f = render_stages(args, out, jobs)
    chosen = select(train_stages(args, out, f, jobs), out)
    eval_stages(args, out, f, chosen, jobs)
    pretrained_stages(args, out, jobs)
    print("\n" + summary(out, chosen, args))
    total = time.perf_counter() - t0
    print(f"training comparison finished in {total / 60:.1f} min; report: "
          f"{out / 'report' / 'report.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
