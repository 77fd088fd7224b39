"""Template banks cropped by the queries' rule: the square of the object's 2D box.

``matcher.predict`` crops a photo by its detection box only (``posekit.geometry.crops.bbox_crop``:
a square of side ``max(w, h) * scale`` around the box), so the templates must be cropped the
same way (``matcher.recrop``: each template by the box of its own mask). A bank that is already
such a crop at the model's input size and scale is used as it is; any other bank is re-cropped
once into ``CACHE/<stem>.bbox<size>s<scale>.h5`` (``CACHE``: ``--cache-dir``, default the bank's
folder) and reused while the source's path, size and modification time are unchanged
(``matcher.data.recrop.source_stamp``). The network's features are then stored in that file
(``matcher.index``'s ``/features``), so the first prediction with a new bank and checkpoint pays
for both, later ones for neither. Render banks at about twice the model's input size: the crop
then downsamples (a 224 px bank re-cropped at 224 px is enlarged by diameter / box side). A bank
smaller than the model's input is refused unless ``--resize`` (then with a warning), as the size
rule of ``matcher.nets.image_input`` says.
"""

from __future__ import annotations

import sys
from pathlib import Path

from matcher.data.recrop import recrop, source_stamp
from matcher.nets.image_input import DataError, size_message
from template_bank import Bank, BankError

RESIZE_HOW = "pass --resize to enlarge them"


def is_bbox_bank(bank: Bank, size: int, scale: float) -> bool:
    """The bank's rows are box crops at ``size`` px and ``scale`` (``matcher.recrop``)."""
    rc = bank.config.get("recrop") or {}
    return (rc.get("method") == "bbox" and int(rc.get("size_px", -1)) == int(size)
            and abs(float(rc.get("scale", -1.0)) - float(scale)) < 1e-9)


def cache_path(src: Path, size: int, scale: float, cache_dir=None) -> Path:
    folder = Path(cache_dir) if cache_dir else src.parent
    return folder / f"{src.stem}.bbox{size}s{scale:g}.h5"


def _fresh(cache: Path, src: Path, size: int, scale: float) -> bool:
    if not cache.is_file():
        return False
    try:
        with Bank(cache) as bank:
            rc = bank.config.get("recrop") or {}
            return is_bbox_bank(bank, size, scale) and all(
                rc.get(k) == v for k, v in source_stamp(src).items())
    except (BankError, OSError):
        return False  # unreadable: rebuilt


def check_enlarging(bank: Bank, size: int, resize: bool) -> None:
    """The size rule (``matcher.nets.image_input``): a bank smaller than the model's input
    (a 64 px bank for a 224 px model) would be enlarged into every box crop, blurred; refused
    unless ``--resize``, and then said."""
    side = min(bank.image_size)
    if side >= size:
        return
    if not resize:
        raise DataError(size_message(f"--bank {bank.path}", bank.image_size, size, RESIZE_HOW)
                        + "; or render the bank at about twice the model's size")
    print(f"warning: --bank {bank.path}: {side} px templates enlarged to the model's {size} "
          f"px (--resize); render the bank at about twice that size for sharp crops",
          file=sys.stderr)


def bbox_bank(src, size: int, scale: float = 1.0, cache_dir=None,
              progress: bool = True, resize: bool = False) -> Path:
    """The path of a bank of ``src``'s templates cropped by their boxes (module docstring)."""
    src = Path(src)
    with Bank(src) as bank:
        if bank.kind != "templates":
            raise BankError(f"--bank {src}: holds {bank.kind}, not templates")
        if is_bbox_bank(bank, size, scale):
            return src
        check_enlarging(bank, size, resize)
    cache = cache_path(src, size, scale, cache_dir)
    if not _fresh(cache, src, size, scale):
        cache.parent.mkdir(parents=True, exist_ok=True)
        if progress:
            print(f"matcher.predict: cropping {src} by the templates' boxes -> {cache} "
                  f"(once per bank)", flush=True)
        recrop(src, cache, size, scale, progress=progress, overwrite=cache.exists())
    return cache
