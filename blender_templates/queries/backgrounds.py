"""The backgrounds of one query job (``--backgrounds``): a pool of the packaged photos, a
folder used whole, Blender's HDRIs, or none (the finders are ``blender_templates.photos``)."""

from __future__ import annotations

import sys
from pathlib import Path

from ..errors import InputError
from ..photos import blender_hdris, folder_images, load_photos, pool_photos, random_crop
from .config import BACKGROUNDS, photo_pool_of


class Backgrounds:
    """The backgrounds of one query job: photos (a pool of the packaged ones, or a folder used
    whole), Blender's HDRIs, or none; :meth:`record` says which, for the bank's config."""

    def __init__(self, q: dict):
        mode = q["backgrounds"]
        self.photos, self.names, self.hdris = [], [], []
        self.pool = photo_pool_of(q) if mode in BACKGROUNDS else "folder"
        if mode == "auto":
            mode = "photos" if pool_photos(self.pool) else "hdri"
            if mode == "hdri":
                print(f"warning: no background photos of pool {self.pool!r} found in this "
                      f"Python (pip install scikit-image); using Blender's HDRIs as "
                      f"backgrounds", file=sys.stderr)
        if mode in ("photos", "mixed"):
            paths = pool_photos(self.pool)
            if not paths and mode == "photos":
                raise InputError(f"--backgrounds photos: no photos of pool {self.pool!r} found "
                                 f"(pip install scikit-image, or pass --backgrounds DIR / hdri "
                                 f"/ none)")
            if paths:
                self.photos, self.names = load_photos(paths)
        elif mode not in BACKGROUNDS:  # a folder: every image in it, whatever photo_pool says
            paths = folder_images(Path(mode))
            if not paths:
                raise InputError(f"--backgrounds {mode}: no images in this folder")
            self.photos, self.names = load_photos(paths)
        if mode in ("hdri", "mixed"):
            self.hdris = [str(p) for p in blender_hdris()]
            if not self.hdris:
                raise InputError("--backgrounds hdri: this Blender has no "
                                 "datafiles/studiolights/world/*.exr")

    def record(self) -> dict:
        """{"photo_pool", "photos" (file names), "hdris" (file names)} of the bank's config."""
        return {"photo_pool": self.pool if self.photos else "none",
                "photos": [Path(n).name for n in self.names],
                "hdris": [Path(h).name for h in self.hdris]}

    def draw(self, rng, size: int):
        """("photo", uint8 image, name) | ("hdri", path, path) | ("none", None, "")."""
        kinds = (["photo"] if self.photos else []) + (["hdri"] if self.hdris else [])
        if not kinds:
            return "none", None, ""
        kind = kinds[int(rng.integers(len(kinds)))]
        if kind == "photo":
            i = int(rng.integers(len(self.photos)))
            return "photo", random_crop(self.photos[i], size, rng), self.names[i]
        i = int(rng.integers(len(self.hdris)))
        return "hdri", self.hdris[i], self.hdris[i]
