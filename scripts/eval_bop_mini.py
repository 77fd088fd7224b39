"""The whole chain on real photographs: BOP frames -> query sets, CAD -> templates, evaluation.

    python scripts/eval_bop_mini.py --demo out/demo --out out/real [--bop ../shared/data/bop_mini]
    python scripts/eval_bop_mini.py --checkpoint RUN --out out/real [--global-checkpoint RUN2]

``--demo DIR``: the local and global checkpoints that ``scripts/training_comparison.py`` chose
on its validation objects (``DIR/selection.json``). The real photographs are never used for a
choice.

The LINEMOD cat (obj 6, 3 frames) and the Occlusion-LINEMOD can and cat (obj 5, 6, one frame) of
the small BOP sample are unseen objects for a network trained on the synthetic training set only
(``scripts/training_comparison.py``). The script crops the real frames as the protocol does
(LINEMOD virtual box, ``python -m matcher.prepare``), renders 301 templates per object at the
network's input size (``scripts/render.py``), and evaluates with ``python -m matcher.eval``
(search over the templates of both objects: recognition is part of the task). Report:
``OUT/report/report.md``.

``--tless``: the T-LESS protocol (602 x 36 templates per object, box crops, search within the
known object, VSD recall with the projective-distance translation) on synthetic scenes of the two
T-LESS models of bop_mini (rendered with ``--test-set``: never trained on), report
``OUT/report_tless/report.md``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from matcher.nets.checkpoint import model_config

ROOT = Path(__file__).resolve().parents[1]


def run(cmd) -> None:
    shown = " ".join(str(c) for c in cmd).replace(sys.executable, "python")
    print(f"$ {shown}", flush=True)
    if subprocess.call([str(c) for c in cmd], cwd=ROOT) != 0:
        sys.exit(f"eval_bop_mini: failed: {shown}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bop", default=str(ROOT.parent / "shared" / "data" / "bop_mini"))
    ap.add_argument("--demo", help="a scripts/training_comparison.py folder: its chosen "
                                   "checkpoints")
    ap.add_argument("--checkpoint", help="local-feature checkpoint (run or run/best)")
    ap.add_argument("--global-checkpoint", help="also evaluate this (global) checkpoint")
    ap.add_argument("--out", default="out/real")
    ap.add_argument("--tless", action="store_true",
                    help="also the T-LESS protocol on synthetic scenes of the T-LESS models "
                         "(bop_mini has no T-LESS images with ground truth): 602 x 36 templates "
                         "per object, box crops, search within the known object, VSD")
    ap.add_argument("--tless-queries", type=int, default=20, help="scenes per T-LESS object")
    args = ap.parse_args(argv)
    if args.demo:
        chosen = json.loads((Path(args.demo) / "selection.json").read_text())
        args.checkpoint = args.checkpoint or chosen["local"]["checkpoint"]
        args.global_checkpoint = args.global_checkpoint or chosen["global"]["checkpoint"]
    if not args.checkpoint:
        ap.error("--checkpoint or --demo is required")
    bop, out, py = Path(args.bop), Path(args.out), sys.executable
    if not (bop / "lm" / "models").is_dir():
        sys.exit(f"eval_bop_mini: {bop} is not the bop_mini folder (no lm/models)")
    size = str(model_config(args.checkpoint)["input_size"])  # a run dir or pretrained[:NAME]
    out.mkdir(parents=True, exist_ok=True)
    models = bop / "lm" / "models"
    lm_q, lmo_q, bank = out / "lm_cat.h5", out / "lmo_can_cat.h5", out / f"lm_bank_{size}.h5"
    if not lm_q.exists():  # cat is an unseen object of LINEMOD split2
        run([py, "-m", "matcher.prepare", "--dataset", "lm", "--root", bop / "lm", "--split",
             "split2", "--test-set", "unseen", "--obj-ids", "6", "--size", size, "--out", lm_q])
    if not lmo_q.exists():
        run([py, "-m", "matcher.prepare", "--dataset", "lmo", "--root", bop / "lmo", "--models",
             models, "--split", "split1", "--test-set", "all", "--obj-ids", "5,6", "--size",
             size, "--out", lmo_q])
    if not bank.exists():
        run([py, ROOT / "scripts" / "render.py", "--models", models, "--obj-ids", "5,6",
             "--preset", "lm", "--size", size, "--out", bank])
    # --reindex: the checkpoints share the bank, whose /features hold one checkpoint's at a time
    # --group banks: the cat frames are searched over can and cat templates (recognition counts)
    # --overwrite: a rerun replaces this script's own previous reports (eval refuses others)
    ev = [py, "-m", "matcher.eval", "--bank", bank, "--queries", lm_q, lmo_q, "--figures", "8",
          "--reindex", "--group", "banks", "--overwrite"]
    run([*ev, "--checkpoint", args.checkpoint, "--ablations", "--out", out / "report"])
    if args.global_checkpoint:
        run([*ev, "--checkpoint", args.global_checkpoint, "--out", out / "report_global"])
        run([py, "-m", "matcher.compare", out / "report" / "metrics.json",
             out / "report_global" / "metrics.json", "--append-to",
             out / "report" / "report.md"])
    if args.tless:
        tless(bop / "tless" / "models", out, size, args)
    print(f"report: {out / 'report' / 'report.md'}")
    return 0


def tless(models: Path, out: Path, size: str, args) -> None:
    """T-LESS protocol (paper Sec. 4.4) on synthetic box-cropped scenes of the T-LESS models."""
    py, render = sys.executable, ROOT / "scripts" / "render.py"
    big, bank = out / f"tless_render_{2 * int(size)}.h5", out / f"tless_bank_{size}.h5"
    queries = out / "tless_synthetic.h5"
    if not bank.exists():  # rendered at twice the size, then cropped by each template's box
        if not big.exists():
            run([py, render, "--models", models, "--preset", "tless", "--size",
                 str(2 * int(size)), "--out", big])
        run([py, "-m", "matcher.recrop", big, bank, "--size", size])
    if not queries.exists():
        run([py, render, "--mode", "queries", "--test-set", "--models", models, "--crop",
             "bbox", "--set-query", "hemisphere=full", "--num-queries",
             args.tless_queries, "--scene-seed", "7", "--size", size, "--out", queries])
    run([py, "-m", "matcher.eval", "--bank", bank, "--queries", queries, "--known-object",
         "--vsd", "--models", models, "--figures", "8", "--reindex", "--overwrite", "--checkpoint",
         args.checkpoint, "--out", out / "report_tless"])


if __name__ == "__main__":
    raise SystemExit(main())
