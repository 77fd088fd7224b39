"""Image files, read one way for every command (Pillow).

Each reader takes the caller's error class (``BopFormatError``, ``PrepareError``,
``ScoreError``, ``PredictError``, ...), so that a command keeps its own error, and exit code,
while the messages stay the same everywhere and name the file: ``PATH: image not found`` for a
missing path (or ``None``: a scene without that image), ``PATH: unreadable image (CAUSE)`` for
a file Pillow cannot identify or decode (truncated, not an image).

The pixels are converted inside the ``with`` block: a closed Pillow image refuses every
operation, and decoding errors of a truncated file surface only then.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numpy as np

T = TypeVar("T")


def _read(path: Path | str | None, error: type[Exception], decode: Callable[..., T]) -> T:
    from PIL import Image, UnidentifiedImageError

    if path is None or not Path(path).is_file():
        raise error(f"{path}: image not found")
    try:
        with Image.open(path) as image:
            return decode(image)
    except (UnidentifiedImageError, OSError) as err:
        raise error(f"{path}: unreadable image ({err})") from None


def read_rgb(path: Path | str | None, error: type[Exception] = ValueError) -> np.ndarray:
    """(H, W, 3) uint8 RGB, sRGB as stored; grey, palette and RGBA images are converted (the
    alpha channel is dropped)."""
    return _read(path, error, lambda im: np.asarray(im.convert("RGB"), dtype=np.uint8))


def read_stored(path: Path | str | None, error: type[Exception] = ValueError) -> np.ndarray:
    """The pixel values as stored, unconverted: (H, W) for grey, 16-bit (BOP depth) or binary
    images, (H, W, C) for colour ones."""
    return _read(path, error, np.asarray)


def read_hw(path: Path | str | None, error: type[Exception] = ValueError) -> tuple[int, int]:
    """(height, width) in pixels from the file's header; the pixels are not decoded."""
    width, height = _read(path, error, lambda im: im.size)
    return int(height), int(width)
