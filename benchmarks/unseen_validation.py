"""Networks compared on the out-of-family objects (``posekit/datasets/unseen_objects.json``),
in both crop regimes, with a delta sweep: the table every choice of the shipped model is made on.

    bash benchmarks/unseen_render.sh val                      # the banks (out/unseen/val)
    python benchmarks/unseen_validation.py --set val --out out/unseen_eval \\
        --checkpoints pretrained:lite0-occlusion,out/ckpt/lite0-raw7n --regimes aligned

Regimes (``benchmarks/unseen_render.sh``): ``aligned``, 301 templates per object without
in-plane angles against virtual-box crops with no roll (the paper's protocol); ``box``, level-2
templates x 36 in-plane angles box-cropped as ``matcher.predict`` does, against box crops of
any roll; ``frames`` and ``frames_wb``, the aligned regime's scenes rendered as whole frames
(by Cycles, and by Blender's Workbench engine: another renderer than the templates') and
cropped by ``matcher.prepare``. All objects of the set are searched together. Each
(checkpoint, regime) is one ``matcher.eval --ablations`` run (kept: a rerun evaluates only what is
missing); the bank's
features are recomputed when the checkpoint changes (``--reindex``). Writes ``OUT/SET.md``
(Acc15 +- one binomial standard error, recognition, per delta) and ``OUT/SET.json``.
``--set test`` scores the test objects: once, after every choice.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# regime -> (templates, queries): the crop-camera scenes of both regimes, and the aligned
# regime's full frames cropped by matcher.prepare, rendered by Cycles ("frames") and by
# Blender's Workbench engine ("frames_wb": a renderer the templates were not made with)
REGIMES = {"aligned": ("t_lm.h5", "q_aligned.h5"), "box": ("t_l2_ip36.bbox.h5", "q_box.h5"),
           "frames": ("t_lm.h5", "q_frames_aligned.h5"),
           "frames_wb": ("t_lm.h5", "q_frames_wb_aligned.h5")}


def evaluate(ckpt: str, regime: str, data: Path, out: Path, deltas: str) -> dict:
    """``matcher.eval`` of one checkpoint on one regime (kept in ``out``); its metrics."""
    bank, queries = (data / f for f in REGIMES[regime])
    metrics = out / "metrics.json"
    if not metrics.is_file():
        cmd = [sys.executable, "-m", "matcher.eval", "--checkpoint", ckpt, "--bank", bank,
               "--queries", queries, "--out", out, "--overwrite", "--ablations", "--deltas",
               deltas, "--figures", "0", "--reindex", "--no-progress"]
        print("$ " + " ".join(map(str, cmd)).replace(sys.executable, "python"), flush=True)
        if subprocess.call([str(c) for c in cmd], cwd=ROOT) != 0:
            sys.exit(f"unseen_validation: matcher.eval failed for {ckpt} on {regime}")
    return json.loads(metrics.read_text())


def rows_of(name: str, regime: str, m: dict) -> list[dict]:
    (entry,) = m["sets"].values()
    out = []
    for variant, s in entry["variants"].items():
        out.append({"checkpoint": name, "regime": regime, "variant": variant,
                    "acc15": s["acc15"], "acc15_se": s["acc15_se"],
                    "recognition": s["recognition"]["overall"], "queries": s["queries"],
                    "per_object": {k: v["acc15"] for k, v in s["per_object"].items()}})
    return out


def table(rows: list[dict]) -> str:
    lines = ["| checkpoint | regime | variant | Acc15 | recognition | queries |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['checkpoint']} | {r['regime']} | {r['variant']} | "
                     f"{100 * r['acc15']:.1f} +- {100 * r['acc15_se']:.1f} % | "
                     f"{100 * r['recognition']:.1f} % | {r['queries']} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", default="val", choices=["val", "test"])
    ap.add_argument("--data", default="out/unseen", help="benchmarks/unseen_render.sh's OUT")
    ap.add_argument("--out", default="out/unseen_eval")
    ap.add_argument("--checkpoints", required=True,
                    help="comma-separated checkpoints, each CKPT or NAME=CKPT (NAME: its row)")
    ap.add_argument("--regimes", default="aligned,box", help=f"some of {', '.join(REGIMES)}")
    ap.add_argument("--deltas", default="0,0.1,0.2,0.3,0.4,0.5")
    args = ap.parse_args(argv)
    data, out = Path(args.data) / args.set, Path(args.out) / args.set
    regimes = args.regimes.split(",")
    bad = [r for r in regimes if r not in REGIMES]
    if bad:
        sys.exit(f"unseen_validation: --regimes {bad}: expected {sorted(REGIMES)}")
    rows = []
    for item in args.checkpoints.split(","):
        name, _, ckpt = item.rpartition("=")
        name = name or ckpt.rstrip("/").replace("pretrained:", "").split("/")[-1]
        for regime in regimes:
            rows += rows_of(name, regime, evaluate(ckpt, regime, data, out / name / regime,
                                                   args.deltas))
    out.mkdir(parents=True, exist_ok=True)
    (out.parent / f"{args.set}.json").write_text(json.dumps(rows, indent=1) + "\n")
    (out.parent / f"{args.set}.md").write_text(table(rows))
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
