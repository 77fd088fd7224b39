"""Write a checkpoint of a frozen-trunk network (no head, nothing trained): a run directory
that every command taking ``--checkpoint`` reads, like a trained one.

    python scripts/export_frozen.py --model lite0-raw7n --delta 0.4 --out out/frozen_raw7n
    python scripts/export_frozen.py --model lite0-raw7n --delta 0.4 --export lite0-frozen

The weights are the ImageNet trunk's (the weights package must be installed); ``config.json``
records the model, ``pair_objects: []`` (no object was trained on) and ``search.delta``, the
occlusion threshold of Sim* chosen on the validation objects, which ``matcher.eval`` and
``matcher.predict`` use when ``--delta`` is not given. ``--export NAME`` writes it to
``matcher/pretrained/NAME/`` (``MODEL_CARD.md`` is written by hand from the measured tables).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from matcher.nets import checkpoint  # noqa: E402
from matcher.nets.models import MODELS, build_model  # noqa: E402
from matcher.search.similarity import check_delta  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    raw = sorted(n for n, cls in MODELS.items() if getattr(cls, "raw", False))
    ap.add_argument("--model", required=True, choices=raw, help="a frozen-trunk network")
    ap.add_argument("--delta", type=float, required=True, help="Sim*'s occlusion threshold")
    where = ap.add_mutually_exclusive_group(required=True)
    where.add_argument("--out", help="run directory to write (new or a previous export)")
    where.add_argument("--export", metavar="NAME", help="write matcher/pretrained/NAME")
    args = ap.parse_args(argv)
    try:
        check_delta(args.delta, "--delta")
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else checkpoint.PRETRAINED_DIR / args.export
    if out.exists() and any(p.name not in checkpoint.RUN_FILES for p in out.iterdir()):
        print(f"error: --out {out}: holds files that are not a checkpoint's; choose another "
              f"folder", file=sys.stderr)
        return 2
    model = build_model(args.model)
    checkpoint.save(out, model, {"pair_objects": [], "banks": {}, "epoch": 0, "step": 0,
                                 "search": {"delta": args.delta},
                                 "train": {"model": args.model, "epochs": 0,
                                           "note": "frozen ImageNet trunk, nothing trained"}})
    print(f"{out}: {args.model}, delta {args.delta}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
