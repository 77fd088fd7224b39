"""``python -m matcher.index``: template features of a checkpoint into template banks.

    python -m matcher.index --checkpoint runs/base --bank bank.h5 [--batch N] [--dtype float16]
                            [--precision float32|bfloat16] [--resize]

Every bank is checked (readable, of templates, at the model's input size unless ``--resize``,
writable) before the first forward; then ``matcher.search.feature_store.index_bank`` writes
each one's ``/features`` (stale ones replaced, an interrupted run resumed).

Exit codes (``template_bank.command``): 0 done, 2 bad input (named file and cause), 130
interrupted (the rows written so far are kept; a rerun resumes).
"""

from __future__ import annotations

import argparse
import sys

import torch

from matcher import guard
from matcher.nets.checkpoint import Checkpoint, CheckpointError
from matcher.nets.image_input import check_size
from matcher.nets.inference import PRECISIONS
from matcher.search.feature_store import RESIZE_HOW, index_bank
from template_bank import Bank, BankError
from template_bank.command import EXIT_USAGE, run_command
from template_bank.features import check_writable


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m matcher.index", description=__doc__.split(
        "\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True,
                    help="training run directory, or pretrained[:NAME] (a shipped model)")
    ap.add_argument("--bank", required=True, nargs="+", help="template bank(s) (.h5)")
    ap.add_argument("--batch", type=int, help="templates per forward (default: 64 on a GPU; on "
                                               "the CPU 2 at 224 px, 24 at 64 px: "
                                               "matcher.nets.inference.forward_batch)")
    ap.add_argument("--dtype", default="float16", choices=["float16", "float32"],
                    help="storage type of the features")
    ap.add_argument("--precision", default="float32", choices=PRECISIONS,
                    help="the network's arithmetic: float32 (default) or bfloat16 autocast "
                         "(1.4x faster on CPU, features within ~5 %%; matcher.nets.inference)")
    ap.add_argument("--device", type=guard.device_arg,
                    default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--resize", action="store_true", help="resize bank images that are not at "
                    "the model's input size (bilinear RGB, nearest masks); else they are refused")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.batch is not None and args.batch < 1:
        print(f"matcher.index: error: --batch {args.batch}: must be >= 1", file=sys.stderr)
        return EXIT_USAGE

    def work():
        ck = Checkpoint.resolve(args.checkpoint)  # once: config, sha256 and size from here on
        for path in args.bank:  # every bank readable and of templates before the first forward
            with Bank(path) as b:
                if b.kind != "templates":
                    raise BankError(f"{path}: holds {b.kind}, not templates")
                check_size(b, ck.input_size, args.resize, RESIZE_HOW)  # the one size check
            check_writable(path)
        for path in args.bank:
            fs = index_bank(ck, path, batch=args.batch, dtype=args.dtype, device=args.device,
                            precision=args.precision)
            print(f"{path}: features {fs.shape} {fs.dtype} of {fs.extractor} "
                  f"(checkpoint {ck.sha256[:12]})")

    return run_command("matcher.index", work,
                       bad_input=(BankError, CheckpointError, OSError, ValueError),
                       on_interrupt=lambda: "the rows written so far are kept; rerun to resume")


if __name__ == "__main__":
    raise SystemExit(main())
