"""Load the declarative dataset definitions in the repository's ``datasets/`` folder.

The folder is not a Python package (a package named ``datasets`` would shadow Hugging Face's).
Each ``datasets/<name>.json`` declares a dataset's objects, splits, symmetries, camera and crop
convention; a definition with ``"base"`` inherits its objects and camera from another one (O-LM
from LINEMOD). ``TEMPLATE_POSE_DATASETS`` overrides the folder's location.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from .objects import ObjectInfo

_KEYS = {"name", "title", "doc", "source", "base", "objects", "object_ids", "symmetry_doc",
         "splits", "seen_holdout", "camera", "crop", "templates", "metric", "test_only",
         "test_list", "material"}


def definitions_dir() -> Path:
    env = os.environ.get("TEMPLATE_POSE_DATASETS")
    return Path(env) if env else Path(__file__).resolve().parents[1] / "datasets"


@dataclass
class DatasetDef:
    """One dataset: objects by id, splits (unseen object ids per split) and conventions."""

    name: str
    objects: dict[int, dict]
    splits: dict[str, list[int]]
    raw: dict = field(repr=False)

    @property
    def object_ids(self) -> list[int]:
        return sorted(self.objects)

    def unseen(self, split: str) -> list[int]:
        if split not in self.splits:
            raise KeyError(f"dataset {self.name!r} has no split {split!r}; splits are "
                           f"{sorted(self.splits)}")
        return sorted(self.splits[split])

    def seen(self, split: str) -> list[int]:
        return sorted(set(self.object_ids) - set(self.unseen(split)))

    def object_info(self, obj_id: int, **overrides) -> ObjectInfo:
        """An ``ObjectInfo`` from the definition (mesh checksum etc. given by the caller)."""
        obj = self.objects[int(obj_id)]
        values = {"obj_id": obj_id, "name": obj.get("name", f"obj_{obj_id:06d}"),
                  "diameter_mm": obj.get("diameter_mm", 0.0),
                  "symmetry": obj.get("symmetry", {})}
        return ObjectInfo(**{**values, **overrides})

    def __getitem__(self, key: str):
        return self.raw[key]


def load_dataset_def(name: str) -> DatasetDef:
    """Load ``datasets/<name>.json``; raises ``ValueError`` naming the file on any problem."""
    path = definitions_dir() / f"{name}.json"
    if not path.is_file():
        known = sorted(p.stem for p in definitions_dir().glob("*.json"))
        raise ValueError(f"no dataset definition {name!r} ({path}); known: {known}")
    raw = json.loads(path.read_text())
    unknown = set(raw) - _KEYS
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)}")
    if "base" in raw:
        base = load_dataset_def(raw["base"])
        raw = {**{k: v for k, v in base.raw.items() if k in ("camera", "symmetry_doc")}, **raw}
        objects = {i: base.objects[i] for i in raw["object_ids"]}
    else:
        objects = {int(o["obj_id"]): o for o in raw["objects"]}
        if len(objects) != len(raw["objects"]):
            raise ValueError(f"{path}: duplicate obj_id")
    splits = {k: [int(i) for i in v["unseen"]] for k, v in raw.get("splits", {}).items()}
    for split, ids in splits.items():
        missing = set(ids) - set(objects)
        if missing:
            raise ValueError(f"{path}: split {split!r} names unknown objects {sorted(missing)}")
    return DatasetDef(raw["name"], objects, splits, raw)
