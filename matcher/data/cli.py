"""The command lines of ``matcher.data``: their flags, and each run framed by the one runner
(``template_bank.command.run_command``: 0 done, 1 failed (a full disk), 2 bad input or usage,
the message naming the file or option, 130 interrupted; nothing half-written is left).

* ``python -m matcher.prepare`` (:func:`main`) -- ``matcher.data.prepare``: a BOP dataset
  folder -> a query-set bank (its docstring: getting the data, what is written);
* ``python -m matcher.recrop`` (:func:`recrop_main`) -- ``matcher.data.recrop``: a template
  bank re-cropped around each template's mask box.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from matcher.data import recrop
from matcher.data.bop_plan import CROPS, PrepareError
from matcher.data.prepare import DATASETS, prepare, summary
from matcher.data.protocols import TARGETS_FILE
from posekit.bop.io import BopFormatError, PlyError
from template_bank.command import run_command
from template_bank.exceptions import BankError


# ------------------------------------------------------------------ matcher.prepare
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m matcher.prepare",
        description="Convert a BOP dataset folder (download: https://bop.felk.cvut.cz/datasets/) "
                    "into a query-set bank of one protocol's test set, or of any BOP dataset.")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--dataset", "--protocol", dest="dataset", choices=DATASETS,
                       help="dataset definition and protocol: lm (LINEMOD), lmo (Occlusion-"
                            "LINEMOD, test only), tless (T-LESS BOP'19 test list), or bop (any "
                            "BOP dataset: every instance of the split folder, no protocol)")
    which.add_argument("--definition", type=Path,
                       help="a dataset definition file of your own, in the datasets/*.json "
                            "format (posekit/datasets/__init__.py), instead of --dataset")
    p.add_argument("--root", required=True, type=Path,
                   help="the BOP dataset folder, e.g. /data/bop/lm")
    p.add_argument("--split", help="split1, split2 or split3 (lm, lmo), a definition's split; "
                                   "T-LESS has one split, bop none")
    p.add_argument("--test-set", choices=("seen", "unseen", "all"), default=None,
                   help="seen objects (LM: the 109-frame holdout per object), unseen objects, or "
                        "both (default: unseen; all for a definition without splits)")
    p.add_argument("--train", action="store_true",
                   help="lm (or a definition with seen_holdout): write the training side "
                        "instead, the real frames of the "
                        "split's seen objects that are not in the 109-frame holdout (marked "
                        "purpose=training; every other output is a test set, which "
                        "matcher.train refuses)")
    p.add_argument("--size", type=int, default=224, help="crop side in pixels (64, 224)")
    p.add_argument("--out", required=True, type=Path, help="output bank (.h5)")
    p.add_argument("--obj-ids", help="comma-separated object ids to keep, e.g. 5,6")
    p.add_argument("--crop", help=f"bop only: {' or '.join(CROPS)} (default virtual): the "
                                  f"LINEMOD virtual-box crop or the T-LESS square of the "
                                  f"ground-truth box")
    p.add_argument("--box-side-mm", type=float,
                   help="virtual box side in mm (lm, lmo, bop --crop virtual; default: the "
                        "definition's, 200)")
    p.add_argument("--split-dir", help="split folder inside ROOT (default: test, or "
                                       "test_primesense for tless)")
    p.add_argument("--models", type=Path, help="folder with models_info.json and obj_*.ply "
                                               "(default: ROOT/models, models_cad or models_eval)")
    p.add_argument("--targets", type=Path,
                   help=f"BOP target list ({TARGETS_FILE} form): tless default "
                        f"ROOT/{TARGETS_FILE}; for lmo and definitions it restricts the frames "
                        f"(e.g. the 200 BOP'19 images); for bop, the instances")
    p.add_argument("--min-visib", type=float, default=None,
                   help="tless: keep instances with visib_fract >= this (default: the "
                        "definition's, 0.1 as BOP'19 and the paper; 0 keeps all)")
    p.add_argument("--depth", choices=("auto", "yes", "no"), default="auto",
                   help="store cropped depth: auto = when every frame has depth/ (default)")
    p.add_argument("--batch", type=int, default=32, help="rows per write batch")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    """``matcher.prepare``: a failed write removes its ``OUT.partial`` (``write_plan``)."""
    args = build_parser().parse_args(argv)

    def work():
        print(summary(*prepare(args)))

    return run_command("matcher.prepare", work,
                       bad_input=(PrepareError, BopFormatError, PlyError, BankError, ValueError,
                                  KeyError),
                       on_interrupt=lambda: f"nothing written to {args.out}")


# ------------------------------------------------------------------ matcher.recrop
def recrop_main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m matcher.recrop",
                                 description=recrop.__doc__.split("\n\n")[0])
    ap.add_argument("src", help="rendered template bank")
    ap.add_argument("dst", help="output bank (bbox crops)")
    ap.add_argument("--size", type=int, required=True, help="crop side in px")
    ap.add_argument("--scale", type=float, default=1.0, help="square side = max(w, h) * this")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing output")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)

    def work():
        recrop.check_args(args)
        path = recrop.recrop(args.src, args.dst, args.size, args.scale,
                             progress=not args.quiet, overwrite=args.overwrite)
        print(f"{path}: bbox-cropped templates at {args.size} px")

    # a failed recrop leaves no OUT.partial: nothing to resume (recrop.recrop)
    return run_command("matcher.recrop", work, bad_input=(BankError, OSError, ValueError),
                       on_interrupt=lambda: f"nothing written to {args.dst}")


