"""``python -m template_bank {validate,info,merge}``: inspect, check and join banks.

Exit codes (the table of ``template_bank.command``): 0 success (valid); 1 a bank is invalid or
cannot be read, or the request was refused (merge of an incomplete shard set, an output that
exists or is being written); 2 bad command line; 130 interrupted (Ctrl-C; a merge leaves no
output and no OUT.partial); 141 stdout closed early (``info bank.h5 | head -1``), quietly, as
Unix tools that die of SIGPIPE.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from .command import EXIT_FAILED, EXIT_OK, run_command
from .exceptions import BankError
from .merge import merge_banks
from .reader import Bank
from .validate import validate_bank


def _positive_int(text: str) -> int:
    """--max-problems 0 (or -1) stopped before the first check and printed OK for any file."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _validate(args) -> int:
    status = EXIT_OK
    for path in args.files:
        problems = validate_bank(path, max_problems=args.max_problems)
        if problems:
            status = EXIT_FAILED
            capped = " (the first ones)" if len(problems) >= args.max_problems else ""
            print(f"INVALID {path}: {len(problems)} problem(s){capped}:", file=sys.stderr)
            for message in problems:
                print(f"  {message}", file=sys.stderr)
        else:
            print(f"OK {path}")
    return status


def summary(path: str) -> dict:
    """Machine-readable description of a bank (what ``info --json`` prints)."""
    with Bank(path) as bank:
        obj_ids = bank.read("obj_id")
        counts = dict(zip(*np.unique(obj_ids, return_counts=True), strict=True))
        feats = bank.features
        return {
            "path": str(path), "kind": bank.kind, "schema_version": bank.schema_version,
            "num_rows": len(bank), "image_size": list(bank.image_size),
            "fields": list(bank.fields), "producer": bank.producer,
            "created_utc": bank.created_utc,
            "objects": [{"obj_id": o.obj_id, "name": o.name, "diameter_mm": o.diameter_mm,
                         "symmetric": o.is_symmetric, "rows": int(counts.get(o.obj_id, 0))}
                        for o in bank.objects],
            "features": None if feats is None else {
                "extractor": feats.extractor, "checkpoint_sha256": feats.checkpoint_sha256,
                "shape": list(feats.shape), "dtype": feats.dtype, "complete": feats.complete},
        }


def _info(args) -> int:
    info = summary(args.file)
    if args.json:
        print(json.dumps(info, indent=1))
        return 0
    h, w = info["image_size"]
    print(f"{info['path']}: {info['kind']} bank, schema {info['schema_version']}, "
          f"{info['num_rows']} rows of {w}x{h}, by {info['producer']} at {info['created_utc']}")
    for obj in info["objects"]:
        sym = ", symmetric" if obj["symmetric"] else ""
        print(f"  obj {obj['obj_id']:>4} {obj['name']:<20} {obj['rows']:>7} rows, "
              f"diameter {obj['diameter_mm']:.1f} mm{sym}")
    feats = info["features"]
    print("  features: " + ("none" if feats is None else
                            f"{feats['extractor']} {feats['shape']} {feats['dtype']} "
                            f"ckpt {feats['checkpoint_sha256'][:12]}"
                            f"{'' if feats['complete'] else ' (INCOMPLETE)'}"))
    return 0


def _merge(args) -> int:
    if os.path.exists(args.out) and not args.overwrite:  # the API's message names overwrite=
        raise BankError(f"merge: {args.out}: exists; pass --overwrite to replace it")
    out = merge_banks(args.out, args.shards, overwrite=args.overwrite,
                      allow_partial=args.allow_partial)
    print(f"merged {len(args.shards)} shards into {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m template_bank", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("validate", help="check files against the contract (SCHEMA.md)")
    p.add_argument("files", nargs="+", help="bank or query-set files")
    p.add_argument("--max-problems", type=_positive_int, default=50,
                   help="stop after this many findings (at least 1)")
    p.set_defaults(run=_validate)
    p = sub.add_parser("info", help="print a summary of a bank")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(run=_info)
    p = sub.add_parser("merge", help="join shards into one self-contained bank")
    p.add_argument("out", help="output bank (written atomically)")
    p.add_argument("shards", nargs="+", help="complete shard banks, in row order")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument("--allow-partial", action="store_true",
                   help="merge an incomplete shard set, or shards of different settings "
                        "(refused by default; the merged config records it)")
    p.set_defaults(run=_merge)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)  # a bad command line exits 2 here
    # a bank error is this command's failure (1): an invalid bank, a refused merge
    return run_command("template_bank", lambda: args.run(args), failed=(BankError,))
