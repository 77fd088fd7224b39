"""Backgrounds of query scenes: real photos that ship inside pip packages, a folder of images, or
the HDRIs that ship with Blender (no bpy needed except for :func:`blender_hdris`).

Photos are found by file path, without importing the (heavy) packages: scikit-image's
``skimage/data`` (astronaut, coffee, chelsea, rocket, motorcycle, ...; ``pip install
scikit-image``), scikit-learn's ``sklearn/datasets/images`` (china, flower) and matplotlib's
``mpl-data/sample_data`` (grace_hopper). Whichever are installed are used. Images that cannot be
read are reported by name and skipped; no readable image at all is an error.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from .errors import InputError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
# (package, folder inside it, colour photos in it; None = every image of the folder)
PACKAGED = (
    ("skimage", "data", ("astronaut.png", "coffee.png", "chelsea.png", "rocket.jpg",
                         "motorcycle_left.png", "motorcycle_right.png", "hubble_deep_field.jpg",
                         "immunohistochemistry.png", "ihc.png", "retina.jpg", "colorwheel.jpg",
                         "logo.png", "color.png")),
    ("sklearn", "datasets/images", ("china.jpg", "flower.jpg")),
    ("matplotlib", "mpl-data/sample_data", ("grace_hopper.jpg", "Minduka_Present_Blue_Pack.png")),
)
MAX_SIDE_PX = 640  # photos are kept at most this large in memory


def _package_dir(name: str) -> Path | None:
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0])


def packaged_photos() -> list[Path]:
    """Paths of the colour photos shipped inside the installed packages (may be empty)."""
    out = []
    for package, folder, names in PACKAGED:
        base = _package_dir(package)
        if base is None:
            continue
        for name in names:
            path = base / folder / name
            if path.is_file():
                out.append(path)
    return out


def folder_images(folder: Path) -> list[Path]:
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def blender_hdris() -> list[Path]:
    """The world HDRIs that ship with Blender (``datafiles/studiolights/world/*.exr``)."""
    import bpy

    roots = [bpy.utils.system_resource("DATAFILES", path="studiolights/world")]
    found = []
    for root in roots:
        if root and Path(root).is_dir():
            found += sorted(Path(root).glob("*.exr"))
    return found


def load_photos(paths: list[Path]) -> tuple[list[np.ndarray], list[str]]:
    """Read photos as uint8 (H, W, 3) RGB; returns (images, names); unreadable ones are reported
    on stderr by name and skipped. InputError when none can be read."""
    from PIL import Image

    images, names, bad = [], [], []
    for path in paths:
        try:
            with Image.open(path) as im:
                im = im.convert("RGB")
                scale = MAX_SIDE_PX / max(im.size)
                if scale < 1:
                    im = im.resize((max(1, round(im.width * scale)),
                                    max(1, round(im.height * scale))), Image.BILINEAR)
                images.append(np.asarray(im, dtype=np.uint8).copy())
                names.append(str(path))
        except (OSError, ValueError, SyntaxError) as err:
            bad.append(str(path))
            print(f"warning: background {path} cannot be read ({err}); skipped",
                  file=sys.stderr)
    if not images:
        raise InputError("no readable background photo" + (f" (unreadable: {', '.join(bad)})"
                                                           if bad else "") +
                         "; pass --backgrounds DIR, or pip install scikit-image, or use "
                         "--backgrounds hdri / none")
    return images, names


def random_crop(photo: np.ndarray, size: int, rng: np.random.Generator) -> np.ndarray:
    """A random square part of ``photo`` (20 .. 100 % of its short side, random flip) resized
    to ``size`` x ``size``; uint8 (size, size, 3)."""
    from PIL import Image

    h, w = photo.shape[:2]
    side = max(8, int(min(h, w) * rng.uniform(0.2, 1.0)))
    y = int(rng.integers(0, h - side + 1))
    x = int(rng.integers(0, w - side + 1))
    part = Image.fromarray(photo[y:y + side, x:x + side])
    if rng.random() < 0.5:
        part = part.transpose(Image.FLIP_LEFT_RIGHT)
    return np.asarray(part.resize((size, size), Image.BILINEAR), dtype=np.uint8)
