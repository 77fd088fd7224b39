"""Feature banks: template features of a checkpoint, stored in the bank's ``/features`` group.

    python -m matcher.index --checkpoint runs/base --bank bank.h5 [--batch N] [--dtype float16]
                            [--precision float32|bfloat16] [--resize]

Writes ``/features/maps`` (N, C, h, w) float16 (default) and ``/features/masks`` (N, h, w) uint8
(the template mask mapped to the grid by ``matcher.search.similarity.grid_mask``, mask_rule below),
keyed by the sha256 of ``model.safetensors``: features of another checkpoint are stale and are
replaced (the run says whose): the bank is first copied without them and the copy renamed over
it, because HDF5 never gives a deleted group's space back (the file grew by the size of the
features at every swap); the copy keeps the bank's mode and, for a symlinked bank, replaces the
link's target. A read-only bank (no owner write bit) is refused, naming it: index a copy. An
interrupted run (SIGKILL included) resumes at ``rows_committed`` and gives the same features as
an uninterrupted one; SIGINT exits 130. Global models store their descriptor as (N, D, 1, 1)
with mask_rule ``"global"``. Template images are fed as RGB in [0, 1]; a bank whose image size
differs from the model's input size is refused (exit 2, naming the file and both sizes) unless
``--resize`` (the rule: ``matcher.nets.image_input.fit``).

The network runs traced and frozen on the CPU (``matcher.nets.inference``: the shipped lite0
at 43 templates/s instead of 29 on 2 cores, same features within 1e-5); ``--precision bfloat16``
(62/s, features within about 5 %) is recorded in ``/features`` as extractor ``NAME+bf16``, so
features of the other precision count as stale.

Exit codes: 0 done, 2 bad input (named file and cause), 130 interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import torch

from matcher import guard
from matcher.nets.checkpoint import Checkpoint, CheckpointError
from matcher.nets.image_input import check_size, fit, to_tensor
from matcher.nets.inference import PRECISIONS, forward_batch, inference_forward
from matcher.search.similarity import grid_mask
from template_bank import Bank, BankError, FeatureSet, check_header
from template_bank.features import FeatureWriter, check_writable
from template_bank.lock import WriterLock

MASK_RULE = ("image mask resized (nearest) to the model input, then area-pooled to the grid, "
             "cell kept when > 0 (matcher.search.similarity.grid_mask)")


def template_batch(bank: Bank, rows: range, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """RGB (B, 3, size, size) float in [0, 1] and masks (B, size, size) float of bank rows."""
    imgs, masks = [], []
    for r in rows:
        imgs.append(fit(to_tensor(bank.read("rgb", r)), size))
        m = torch.from_numpy(bank.read("mask", r).astype(np.float32))[None]
        masks.append(fit(m, size, "nearest")[0])
    return torch.stack(imgs), torch.stack(masks)


@torch.no_grad()
def features_of(model, images: torch.Tensor, masks: torch.Tensor | None, forward=None):
    """Model features and grid masks of a batch: local (B, C, h, w) + (B, h, w), or global
    (B, D, 1, 1) + ones (B, 1, 1). ``forward``: the model as a faster batch function
    (``matcher.nets.inference.inference_forward``), else ``model`` itself."""
    f = (forward or model)(images).float()
    if model.is_global:
        return f[:, :, None, None], torch.ones(len(f), 1, 1)
    grid = tuple(f.shape[-2:])
    return f.contiguous(), (grid_mask(masks, grid) if masks is not None else None)


RESIZE_HOW = "pass --resize to resize"


def extractor_name(model, precision: str = "float32") -> str:
    """What ``/features`` records as the extractor: the model's name, ``+bf16`` for features
    computed under bfloat16 autocast (a bank's features of another precision are stale)."""
    return model.config["name"] + ("" if precision == "float32" else "+bf16")


def index_bank(checkpoint: Checkpoint, bank_path, *, batch: int | None = None,
               dtype: str = "float16", device: str = "cpu", progress: bool = True,
               precision: str = "float32") -> FeatureSet:
    """Compute (or finish) the features of every template of ``bank_path`` by ``checkpoint``'s
    model; returns them. Sizes are checked by the caller, at its entry (``check_size``).
    ``precision``: the network's arithmetic (``matcher.nets.inference``). ``batch``: templates
    per forward (default ``forward_batch``: 2 at 224 px on the CPU, 64 on a GPU)."""
    from tqdm import tqdm

    model, sha = checkpoint.load(device), checkpoint.sha256
    bank = Bank(bank_path)
    if bank.kind != "templates":
        raise BankError(f"{bank_path}: holds {bank.kind}, not templates")
    n, size = len(bank), model.input_size
    batch = batch or forward_batch(size, device)
    try:
        check_writable(bank_path)  # before the stale features are announced as replaced
    except (ValueError, BankError):
        bank.close()
        raise
    probe, _ = features_of(model, torch.zeros(1, 3, size, size, device=device), None)
    channels, grid = probe.shape[1], tuple(probe.shape[2:])
    rule = "global" if model.is_global else MASK_RULE
    old, extractor = bank.features, extractor_name(model, precision)
    stale = old is not None and (old.checkpoint_sha256 != sha or str(old.dtype) != dtype
                                 or tuple(old.shape[1:]) != (channels, *grid)
                                 or old.extractor != extractor)
    if stale:
        print(f"{bank_path}: replacing the features of checkpoint {old.checkpoint_sha256[:12]} "
              f"({old.extractor}, {old.shape}) by those of {sha[:12]} (the bank, "
              f"{os.path.getsize(bank_path) / 2**20:.1f} MB, is rewritten without them first)",
              file=sys.stderr)
    bank.close()
    if stale:
        drop_features(bank_path)
    writer = FeatureWriter(bank_path, extractor=extractor, checkpoint_sha256=sha,
                           channels=channels, grid=grid, mask_rule=rule, dtype=dtype)
    start = writer.rows_committed
    if 0 < start < n:
        print(f"{bank_path}: resuming the features of {sha[:12]} at row {start}",
              file=sys.stderr)
    forward = inference_forward(model, precision, device) if start < n else None
    reader = Bank(bank_path)  # a second handle for the images (HDF5 allows r + r+ in-process)
    bar = tqdm(total=n, initial=start, desc=f"features {Path(bank_path).name}", unit="tpl",
               disable=not progress)
    try:
        for s in range(start, n, batch):
            imgs, masks = template_batch(reader, range(s, min(n, s + batch)), size)
            f, m = features_of(model, imgs.to(device), masks.to(device), forward)
            writer.write(s, f.cpu().numpy().astype(dtype), m.cpu().numpy().astype(np.uint8))
            bar.update(len(f))
    except BaseException:  # SIGINT or an error: committed rows stay, the lock is given back
        bar.close()  # ends the bar's line, so that the error message gets its own
        with contextlib.suppress(BankError):
            writer.close()  # raises "written for k of n rows" after closing: expected here
        raise
    finally:
        reader.close()
    bar.close()
    writer.close()
    return FeatureSet.from_bank(Bank(bank_path))


def drop_features(path) -> None:
    """Replace ``path`` by a copy without ``/features`` (under the bank's writer lock).

    The copy replaces the file a symlink points to, not the link (which would become a private
    copy, its target keeping the old features), and takes the bank's mode (a new file gets the
    umask's)."""
    check_writable(path)
    real = Path(path).resolve()
    tmp = real.with_name(f"{real.name}.repack")
    lock = WriterLock(path, "matcher.index: dropping stale features").acquire()
    try:
        with h5py.File(real, "r") as src, h5py.File(tmp, "w") as dst:
            for name in src.attrs:  # keep each attribute's stored type (strings stay strings)
                dst.attrs.create(name, src.attrs[name], dtype=src.attrs.get_id(name).dtype)
            for name in src:
                if name != "features":
                    src.copy(src[name], dst, name=name)
        check_header(tmp)
        shutil.copymode(real, tmp)
        os.replace(tmp, real)
    finally:
        tmp.unlink(missing_ok=True)
        lock.release()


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
        return guard.EXIT_USAGE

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

    return guard.run_cli("matcher.index", work, bad_input=(BankError, CheckpointError, OSError,
                                                          ValueError),
                         on_interrupt=lambda: "the rows written so far are kept; rerun to resume")


if __name__ == "__main__":
    raise SystemExit(main())
