"""Contact sheet of a bank as a PNG (numpy + zlib only): ``python -m blender_templates.preview
BANK.h5 OUT.png [--rows 0:64] [--cols 16] [--what rgb|mask|depth]``."""

from __future__ import annotations

import argparse
import struct
import zlib

import numpy as np


def write_png(path: str, image: np.ndarray) -> None:
    """Write (H, W, 3) or (H, W) uint8 as an 8-bit RGB PNG."""
    image = np.asarray(image, np.uint8)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    h, w, _ = image.shape
    raw = b"".join(b"\x00" + image[y].tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    with open(path, "wb") as handle:
        handle.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
                     + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def contact_sheet(images: np.ndarray, cols: int) -> np.ndarray:
    """(N, H, W, 3) uint8 -> one (rows * H, cols * W, 3) image, row-major, black padding."""
    n, h, w = images.shape[:3]
    rows = -(-n // cols)
    sheet = np.zeros((rows * h, cols * w, 3), np.uint8)
    for i in range(n):
        r, c = divmod(i, cols)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = images[i]
    return sheet


def _as_rgb(bank, what: str, rows: slice) -> np.ndarray:
    if what == "rgb":
        return bank.read("rgb", rows)
    if what == "mask":
        return np.repeat(bank.read("mask", rows)[..., None] * 255, 3, axis=-1).astype(np.uint8)
    depth = bank.read("depth", rows).astype(np.float64)
    valid = depth > 0
    lo, hi = (np.percentile(depth[valid], [1, 99]) if valid.any() else (0.0, 1.0))
    grey = np.where(valid, 255 - 200 * np.clip((depth - lo) / max(hi - lo, 1e-9), 0, 1), 0)
    return np.repeat(grey[..., None], 3, axis=-1).astype(np.uint8)


def main(argv: list[str] | None = None) -> int:
    from template_bank import Bank

    p = argparse.ArgumentParser(prog="python -m blender_templates.preview", description=__doc__)
    p.add_argument("bank")
    p.add_argument("out")
    p.add_argument("--rows", default="0:64", help="rows START:STOP[:STEP] (default 0:64)")
    p.add_argument("--cols", type=int, default=16)
    p.add_argument("--what", choices=("rgb", "mask", "depth"), default="rgb")
    args = p.parse_args(argv)
    parts = [int(v) if v else None for v in args.rows.split(":")]
    with Bank(args.bank) as bank:
        index = np.arange(len(bank))[slice(*parts)]
        images = np.concatenate([_as_rgb(bank, args.what, slice(int(i), int(i) + 1))
                                 for i in index])
        write_png(args.out, contact_sheet(images, args.cols))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
