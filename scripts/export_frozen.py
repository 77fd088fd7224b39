"""Write a checkpoint of a frozen-trunk network (no head, nothing trained), or of a trained
head mixed with the frozen trunk's own features (``lite0-mix``): a run directory that every
command taking ``--checkpoint`` reads, like a trained one.

    python scripts/export_frozen.py --model lite0-raw7n --delta 0.4 --out out/frozen_raw7n
    python scripts/export_frozen.py --model lite0-mix --head pretrained:lite0-occlusion \
        --mix 0.5,0.5,0 --delta 0.2 --out out/mix

The weights are the ImageNet trunk's (the weights package must be installed); ``config.json``
records the model, ``pair_objects: []`` (no object was trained on) and ``search.delta``, the
occlusion threshold of Sim* chosen on the validation objects, which ``matcher.eval`` and
``matcher.predict`` use when ``--delta`` is not given. ``lite0-mix`` takes the head's weights
from ``--head`` (a ``lite0`` checkpoint; its ``pair_objects`` and ``val_objects`` are kept, so
the seen-object checks still hold) and the parts' weights ``--mix`` (head, stride 8, block 7;
nothing is trained). ``--export NAME`` writes it to
``matcher/pretrained/NAME/`` (``MODEL_CARD.md`` is written by hand from the measured tables).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from matcher.nets import checkpoint
from matcher.nets.models import MODELS, build_model
from matcher.search.similarity import check_delta

MIXED = "lite0-mix"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    raw = sorted(n for n, cls in MODELS.items() if getattr(cls, "raw", False))
    ap.add_argument("--model", required=True, choices=[*raw, MIXED],
                    help="a frozen-trunk network, or lite0-mix")
    ap.add_argument("--head", help=f"{MIXED}: the trained lite0 checkpoint of the head")
    ap.add_argument("--mix", help=f"{MIXED}: weights of head, stride 8, block 7 (sum 1)")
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
    try:
        model, record = _mixed(args) if args.model == MIXED else _frozen(args)
    except (ValueError, checkpoint.CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    checkpoint.save(out, model, {**record, "search": {"delta": args.delta}})
    print(f"{out}: {args.model}, delta {args.delta}")
    return 0


def _frozen(args):
    if args.head or args.mix:
        raise ValueError(f"--head and --mix are options of {MIXED}")
    return build_model(args.model), {
        "pair_objects": [], "banks": {}, "epoch": 0, "step": 0,
        "train": {"model": args.model, "epochs": 0, "note": "frozen ImageNet trunk"}}


def _mixed(args):
    if not (args.head and args.mix):
        raise ValueError(f"{MIXED} needs --head and --mix")
    mix = [float(w) for w in args.mix.split(",")]
    dim = sum(c for c, w in zip(MODELS[MIXED].PARTS, mix, strict=False) if w > 0)
    head = checkpoint.load_model(args.head, expect="lite0")
    model = build_model(MIXED, imagenet=False, mix=mix, feature_dim=dim)
    model.load_state_dict(head.state_dict())  # lite0's trunk and head, the same names
    rec = checkpoint.read_config(args.head)
    keep = {k: rec[k] for k in ("pair_objects", "val_objects", "banks", "epoch", "step",
                                "train") if k in rec}
    return model, {**keep, "head": str(args.head), "head_sha256": checkpoint.sha256_file(
        checkpoint.resolve_checkpoint(args.head) / "model.safetensors")}


if __name__ == "__main__":
    raise SystemExit(main())
