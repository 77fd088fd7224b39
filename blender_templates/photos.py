"""Photos and HDRIs found by path: the backgrounds of query scenes (``queries.backgrounds``)
and the photo looks of training objects (``scene.meshes``): real photos that ship inside pip
packages, a folder of images, or the HDRIs that ship with Blender (no bpy needed except for
:func:`blender_hdris`).

Photos are found by file path, without importing the (heavy) packages: scikit-image's
``skimage/data`` (astronaut, coffee, chelsea, rocket, motorcycle, ...; ``pip install
scikit-image``), scikit-learn's ``sklearn/datasets/images`` (china, flower) and matplotlib's
``mpl-data/sample_data`` (grace_hopper). Whichever are installed are used. Images that cannot be
read are reported by name and skipped; no readable image at all is an error.

The packaged photos are split into three disjoint pools by file name (:data:`PHOTO_POOLS`):
"train", "val", "test"; the query config's ``photo_pool`` picks one (or "all"), by default the
one of the scene set's purpose. A folder given with ``--backgrounds DIR`` is used whole.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from .errors import InputError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
# (package, folder inside it, colour photos in it)
PACKAGED = (
    ("skimage", "data", ("astronaut.png", "coffee.png", "chelsea.png", "rocket.jpg",
                         "motorcycle_left.png", "motorcycle_right.png", "hubble_deep_field.jpg",
                         "immunohistochemistry.png", "ihc.png", "retina.jpg", "colorwheel.jpg",
                         "logo.png", "color.png")),
    ("sklearn", "datasets/images", ("china.jpg", "flower.jpg")),
    ("matplotlib", "mpl-data/sample_data", ("grace_hopper.jpg", "Minduka_Present_Blue_Pack.png")),
)
# Disjoint photo pools, fixed by file name (training, validation and test scenes
# never share a background). Near-duplicates share a pool (the motorcycle stereo pair;
# immunohistochemistry / ihc, one image under two names). Every pool holds scikit-image photos,
# so none is empty when scikit-image is installed (train 6, val 2, test 3 of its 11 current
# photos); photos not listed here fall into "train".
PHOTO_POOLS = {
    "val": ("motorcycle_left.png", "motorcycle_right.png", "flower.jpg"),
    "test": ("chelsea.png", "immunohistochemistry.png", "ihc.png", "retina.jpg",
             "Minduka_Present_Blue_Pack.png"),
}
POOLS = ("train", "val", "test")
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


def pool_of(path: Path | str) -> str:
    """"train", "val" or "test": the pool of a packaged photo (by file name)."""
    name = Path(path).name
    return next((pool for pool, names in PHOTO_POOLS.items() if name in names), "train")


def pool_photos(pool: str) -> list[Path]:
    """The packaged photos of one pool ("train", "val", "test"), or all of them ("all")."""
    return [p for p in packaged_photos() if pool == "all" or pool_of(p) == pool]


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

