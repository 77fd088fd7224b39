"""Feature banks: template features of a checkpoint, stored in the bank's ``/features`` group
(the command line: ``python -m matcher.index``, ``matcher.search.cli``).

``index_bank`` writes ``/features/maps`` (N, C, h, w) float16 (default) and ``/features/masks``
(N, h, w) uint8 (the template mask mapped to the grid by ``matcher.search.similarity.grid_mask``,
mask_rule below), keyed by the sha256 of ``model.safetensors``: features of another checkpoint
are stale and are replaced (the run says whose): the bank is first rewritten without them
(``template_bank.features.drop_features``: HDF5 never gives a deleted group's space back). A
read-only bank (no owner write bit) is refused, naming it: index a copy. An interrupted run
(SIGKILL included) resumes at ``rows_committed`` and gives the same features as an
uninterrupted one. Global models store their descriptor as (N, D, 1, 1) with mask_rule
``"global"``. Template images are fed as RGB in [0, 1]; a bank whose image size differs from
the model's input size is refused by the caller (``--resize``: the rule of
``matcher.nets.image_input.fit``).

The network runs traced and frozen on the CPU (``matcher.nets.inference``: the shipped lite0
at 43 templates/s instead of 29 on 2 cores, same features within 1e-5); ``--precision bfloat16``
(62/s, features within about 5 %) is recorded in ``/features`` as extractor ``NAME+bf16``, so
features of the other precision count as stale.
"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

import numpy as np
import torch

from matcher.nets.checkpoint import Checkpoint
from matcher.nets.image_input import fit, to_tensor
from matcher.nets.inference import forward_batch, inference_forward
from matcher.search.similarity import grid_mask
from template_bank import Bank, BankError, FeatureSet
from template_bank.features import FeatureWriter, check_writable, drop_features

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


def _stale_features(bank: Bank, bank_path, sha: str, dtype: str, shape: tuple,
                    extractor: str) -> bool:
    """Whether the bank holds features other than these (checkpoint, dtype, (C, h, w) shape,
    extractor); announced on stderr, since they are about to be dropped."""
    old = bank.features
    stale = old is not None and (old.checkpoint_sha256 != sha or str(old.dtype) != dtype
                                 or tuple(old.shape[1:]) != shape
                                 or old.extractor != extractor)
    if stale:
        print(f"{bank_path}: replacing the features of checkpoint {old.checkpoint_sha256[:12]} "
              f"({old.extractor}, {old.shape}) by those of {sha[:12]} (the bank, "
              f"{os.path.getsize(bank_path) / 2**20:.1f} MB, is rewritten without them first)",
              file=sys.stderr)
    return stale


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
    extractor = extractor_name(model, precision)
    stale = _stale_features(bank, bank_path, sha, dtype, (channels, *grid), extractor)
    bank.close()
    if stale:
        drop_features(bank_path, "matcher.index: dropping stale features")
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
