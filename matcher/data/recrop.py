"""Re-crop a template bank around each template's mask box (the T-LESS crop of the templates).

    python -m matcher.recrop IN.h5 OUT.h5 --size 64 [--scale 1.0]

The T-LESS protocol crops a query by the square of its object's bounding box (``matcher.prepare``
and ``scripts/render.py --mode queries --crop bbox``); templates must be cropped the same way,
or the object fills the query crop but only the middle of a virtual-box template. This tool
applies ``posekit.geometry.crops.bbox_crop`` to every row of a rendered bank (each in-plane
variant gets its own box): colour bilinear, mask and depth nearest (``matcher.data.crop_warp``,
the same sampler as the query crops), ``K`` becomes ``H @ K``; the camera does not move, so
``R_m2c``, ``t_m2c`` and the z-depth values stay. Render the input at about twice ``--size``
so that the crop downsamples. The output is written and validated atomically (BankWriter).
The command line: ``matcher.data.cli``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from matcher.data.crop_warp import CropSampler
from posekit.geometry.crops import bbox_crop, mask_box
from template_bank import Bank, BankError, BankWriter
from template_bank.inputs import refuse_input_out
from template_bank.writer import partial_path

MIN_SIZE = 8  # as matcher.prepare's --size
COPY = ("R_m2c", "t_m2c", "obj_id", "view_dir", "inplane_deg", "view_id", "level")


def recrop_rows(bank: Bank, rows: range, size: int, scale: float) -> tuple[dict, np.ndarray]:
    """The bank arrays of ``rows`` cropped by their mask boxes, and per row whether the object
    touches the render's border (clipped by the render box)."""
    rgb, mask, depth = bank.read("rgb", slice(rows.start, rows.stop)), bank.read(
        "mask", slice(rows.start, rows.stop)), bank.read("depth_mm", slice(rows.start, rows.stop))
    K = bank.read("K", slice(rows.start, rows.stop))
    out = {k: bank.read(k, slice(rows.start, rows.stop)) for k in COPY}
    out.update(rgb=np.zeros((len(rows), size, size, 3), np.uint8),
               mask=np.zeros((len(rows), size, size), np.uint8),
               depth_mm=np.zeros((len(rows), size, size), np.float32), K=np.zeros_like(K))
    clipped = (mask[:, 0].any(axis=1) | mask[:, -1].any(axis=1) | mask[:, :, 0].any(axis=1)
               | mask[:, :, -1].any(axis=1))
    for i, r in enumerate(rows):
        try:
            box = mask_box(mask[i])
        except ValueError as err:
            raise BankError(f"{bank.path}: template row {r} has an empty mask: no box") from err
        crop = bbox_crop(K[i], box, size, scale)
        sampler = CropSampler(crop.H, size, mask[i].shape)
        out["rgb"][i] = sampler.bilinear(rgb[i])
        out["mask"][i] = sampler.nearest(mask[i])
        out["depth_mm"][i] = sampler.nearest(depth[i]) * out["mask"][i]
        out["K"][i] = crop.K_crop
    return out, clipped


def source_stamp(src) -> dict:
    """What identifies the source bank's version for a cached re-crop (``matcher.predict``):
    its resolved path, size in bytes and modification time in ns (a rewrite changes them)."""
    st = Path(src).stat()
    return {"source": str(Path(src).resolve()), "source_bytes": st.st_size,
            "source_mtime_ns": st.st_mtime_ns}


def recrop(src, dst, size: int, scale: float = 1.0, block: int = 256,
           progress: bool = True, overwrite: bool = False) -> Path:
    from tqdm import tqdm

    bank = Bank(src)
    if bank.kind != "templates":
        raise BankError(f"{src}: holds {bank.kind}, not templates")
    config = {**bank.config, "recrop": {"method": "bbox", "size_px": size, "scale": scale,
                                        **source_stamp(src)}}
    writer = BankWriter(dst, "templates", (size, size), config=config,
                        producer="matcher.recrop 1.0", overwrite=overwrite)
    try:  # nothing to resume: a failed recrop leaves no OUT.partial (as matcher.prepare)
        for obj in bank.objects:
            writer.add_object(obj)
        clipped = np.zeros(0, bool)
        for s in tqdm(range(0, len(bank), block), desc="recrop", unit="block",
                      disable=not progress):
            rows, flags = recrop_rows(bank, range(s, min(len(bank), s + block)), size, scale)
            clipped = np.concatenate([clipped, flags])
            writer.append(rows)
        writer.close()
    except BaseException:
        writer.abort()
        partial_path(dst).unlink(missing_ok=True)
        raise
    warn_clipped(src, bank.read("obj_id"), clipped)
    return writer.path


def warn_clipped(src, obj_ids: np.ndarray, clipped: np.ndarray) -> None:
    """Templates whose object touches the render's border: their mask box is the clipped
    object's, not the whole object's, so the box crop of such a template does not match the
    box crop of a photo that shows the whole object (the virtual-box crop clips both alike)."""
    for obj in np.unique(obj_ids):
        n = int(clipped[obj_ids == obj].sum())
        if n:
            print(f"matcher.recrop: warning: {src}: object {int(obj)}: {n} of "
                  f"{int((obj_ids == obj).sum())} templates touch the render's border (the "
                  f"object is larger than the render box); their box crops are of the clipped "
                  f"object: render with box_side_mm above its diameter (scripts/render.py "
                  f"--set box_side_mm=...)", file=sys.stderr)


def check_args(args) -> None:
    """The command line's own terms, before the output is touched (the writer's messages name
    its Python arguments, and a size of 0 came back as h5py's "chunk dimensions")."""
    if args.size < MIN_SIZE:
        raise ValueError(f"--size {args.size}: must be at least {MIN_SIZE} px")
    if not (np.isfinite(args.scale) and args.scale > 0):
        raise ValueError(f"--scale {args.scale}: must be a positive number")
    refuse_input_out(args.dst, [("the source bank", args.src)], ValueError, flag="output")
    if Path(args.dst).exists() and not args.overwrite:
        raise ValueError(f"{args.dst}: exists; pass --overwrite to replace it")
