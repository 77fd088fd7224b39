"""Coarse against refined poses (``matcher.refine``), same model and banks, in one table.

    python benchmarks/refine.py --out out/refine_bench [--checkpoint pretrained] \\
        [--sets lm,demo,val] [--bop ../shared/data/bop_mini]

Sets (each rendered when missing; finished evaluations are kept, so a rerun resumes):

- ``lm``: LINEMOD-protocol synthetic scenes of the bop_mini can and cat (100 occluded scenes per
  object, scene seed 3, ``--test-set``; 301 templates per object; search over both objects,
  ``--query-rotations=-5,0,5`` as the shipped model's table) with BOP's AR from the LINEMOD
  models: the README's set (c).
- ``demo``: the demo's unseen objects 1008, 1009, 1201 (40 occluded scenes each, scene seed
  1, 301 templates each, query rotations): the README's set (a).
- ``val``: the out-of-family validation scenes of ``benchmarks/unseen_render.sh val`` (run it
  first): aligned crops, 270 hard scenes, AR from the models its full frames wrote.
- ``box``: the same objects in the prediction path's regime (the same script's ``q_box``: 270
  hard scenes box-cropped with any camera roll, against 71 views x 36 in-plane angles per
  object box-cropped as ``matcher.predict`` does, ``t_l2_ip36.bbox.h5``).

Per set: Acc15, recognition, median rotation error (right object), median translation error,
AR_MSSD, AR_MSPD, AR_VSD and AR (VSD where the query set's depth shows the scene) for the
coarse and the refined poses, the refinement's fallbacks and its
median time per query. The real bop_mini photographs are ``benchmarks/predict.py``'s (it
scores the coarse and the refined poses of ``matcher.predict``). Output: ``OUT/refine.md``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BOP = ROOT.parent / "shared" / "data" / "bop_mini"
KEYS = (("acc15", "Acc15", 100, "%"), ("median_rotation_error_deg", "median rot.", 1, "deg"),
        ("median_translation_error_mm", "median transl.", 1, "mm"), ("AR_MSSD", "AR_MSSD", 1, ""),
        ("AR_MSPD", "AR_MSPD", 1, ""), ("AR_VSD", "AR_VSD", 1, ""), ("AR", "AR", 1, ""))


def run(cmd) -> None:
    print("$", " ".join(str(c) for c in cmd).replace(sys.executable, "python"), flush=True)
    subprocess.run([str(c) for c in cmd], cwd=ROOT, check=True)


def lm_set(out: Path, bop: Path) -> dict:
    models = bop / "lm" / "models"
    common = ["--models", models, "--obj-ids", "5,6", "--size", "224", "--quiet", "--resume"]
    bank, queries = out / "templates_lm.h5", out / "queries_lm.h5"
    if not bank.exists():
        run([sys.executable, ROOT / "scripts" / "render.py", *common, "--preset", "lm",
             "--out", bank])
    if not queries.exists():
        run([sys.executable, ROOT / "scripts" / "render.py", *common, "--mode", "queries",
             "--num-queries", "100", "--scene-seed", "3", "--test-set", "--out", queries])
    return {"bank": bank, "queries": queries, "models": models,
            "extra": ["--query-rotations=-5,0,5"], "label": "(c) LINEMOD-protocol scenes, "
                                                            "can + cat, 200 queries"}


def demo_set(out: Path, bop: Path) -> dict:
    """The README's set (a): the demo's unseen objects, 40 occluded scenes each (scene seed 1),
    301 templates each; their meshes for BOP's scores come from a one-frame full-frame render,
    which writes the rendered meshes as a BOP models folder."""
    common = ["--models", "training:all", "--obj-ids", "1008,1009,1201", "--quiet", "--resume"]
    bank, queries, frames = out / "templates_test.h5", out / "queries_test.h5", out / "meshes"
    render = [sys.executable, ROOT / "scripts" / "render.py", *common]
    if not bank.exists():
        run([*render, "--size", "224", "--preset", "lm", "--out", bank])
    if not queries.exists():
        run([*render, "--size", "224", "--mode", "queries", "--num-queries", "40",
             "--scene-seed", "1", "--test-set", "--out", queries])
    if not (frames / "models" / "models_info.json").exists():
        run([*render, "--mode", "queries", "--full-frame", "--num-queries", "1", "--test-set",
             "--out", frames])
    return {"bank": bank, "queries": queries, "models": frames / "models",
            "extra": ["--query-rotations=-5,0,5"], "label": "(a) the demo's unseen objects, "
                                                            "120 queries"}


def val_set(out: Path, bop: Path) -> dict:
    d = ROOT / "out" / "unseen" / "val"
    if not (d / "q_aligned.h5").exists():
        sys.exit(f"refine benchmark: {d} is missing; run bash benchmarks/unseen_render.sh val")
    return {"bank": d / "t_lm.h5", "queries": d / "q_aligned.h5", "models": d / "frames" /
            "models", "extra": [], "label": "out-of-family validation, aligned, 270 queries"}


def box_set(out: Path, bop: Path) -> dict:
    d = ROOT / "out" / "unseen" / "val"
    if not (d / "q_box.h5").exists() or not (d / "t_l2_ip36.bbox.h5").exists():
        sys.exit(f"refine benchmark: {d} lacks q_box.h5 or t_l2_ip36.bbox.h5; run bash "
                 f"benchmarks/unseen_render.sh val")
    return {"bank": d / "t_l2_ip36.bbox.h5", "queries": d / "q_box.h5", "models": d / "frames" /
            "models", "extra": [], "label": "out-of-family validation, box crops, 270 queries"}


def evaluate(name: str, s: dict, out: Path, checkpoint: str) -> dict:
    rep = out / f"eval_{name}"
    if not (rep / "metrics.json").exists():
        run([sys.executable, "-m", "matcher.eval", "--checkpoint", checkpoint, "--bank",
             s["bank"], "--queries", s["queries"], "--out", rep, "--overwrite", "--refine",
             "--models", s["models"], "--figures", "0", "--reindex", "--no-progress",
             *s["extra"]])
    m = json.loads((rep / "metrics.json").read_text())
    return next(iter(m["sets"].values()))["variants"]


def row(label: str, pose: str, v: dict) -> str:
    cells = ["-" if k not in v else f"{v[k] * f:.1f} {u}".strip() if "AR" not in k
             else f"{v[k]:.3f}" for k, _, f, u in KEYS]
    extra = (f"{v['refine_fallbacks']} / {v['refine_ms_per_query']:.0f} ms"
             if "refine_fallbacks" in v else "-")
    return f"| {label} | {pose} | " + " | ".join(cells) + \
        f" | {100 * v['recognition']['overall']:.1f} % | {extra} |"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "refine_bench")
    ap.add_argument("--checkpoint", default="pretrained")
    ap.add_argument("--sets", default="lm,demo,val")
    ap.add_argument("--bop", type=Path, default=BOP)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    makers = {"lm": lm_set, "demo": demo_set, "val": val_set, "box": box_set}
    lines = [f"# Coarse against refined poses ({args.checkpoint})", "",
             "| set | pose | " + " | ".join(k[1] for k in KEYS) +
             " | recognition | fallbacks / refine time |",
             "|---|---|" + "---|" * (len(KEYS) + 2)]
    for name in [s for s in args.sets.split(",") if s]:
        if name not in makers:
            sys.exit(f"refine benchmark: unknown set {name!r}; known: {sorted(makers)}")
        s = makers[name](args.out, args.bop)
        variants = evaluate(name, s, args.out, args.checkpoint)
        coarse = next(v for k, v in variants.items() if k != "refined")
        lines += [row(s["label"], "coarse", coarse), row(s["label"], "refined",
                                                          variants["refined"])]
    (args.out / "refine.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
