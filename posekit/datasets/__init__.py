"""The declarative dataset definitions and object sets: package data of ``posekit.datasets``
(read through ``importlib.resources``, so an installed wheel finds them) or a user's file.

The package is ``posekit.datasets``, not ``datasets`` (that name would shadow Hugging Face's);
the scripts that write the object sets (``random_urdfs.py``, ``unseen_objects.py``) stay in the
repository's ``datasets/`` folder. Each ``posekit/datasets/<name>.json`` dataset definition
declares a dataset's objects, splits, symmetries, camera and crop convention; a definition
with ``"base"`` inherits its objects and camera from another one (O-LM from LINEMOD).
``TEMPLATE_POSE_DATASETS`` overrides the folder's location.
:func:`load_dataset_def` loads a built-in definition by name, :func:`load_definition_file` a
user's own file in the same format (``python -m matcher.prepare --definition my.json``); both
validate alike and every error is a ``ValueError`` whose message names the file.

The format (a JSON object; see ``posekit/datasets/lm.json``; unknown keys are refused)
--------------------------------------------------------------------------------
* ``name`` (required): the dataset's name; ``lm``, ``lmo`` and ``tless`` select those
  protocols in ``matcher.prepare``, any other name the generic one
  (``matcher.data.protocols.definition_test_set``).
* ``objects`` (required unless ``base``): a list of ``{"obj_id": int, "name": str,
  "diameter_mm": float, "symmetry": {...}}``; only ``obj_id`` is required; ``symmetry`` is in
  BOP's ``models_info`` form (``symmetries_continuous`` / ``symmetries_discrete``).
* ``base`` + ``object_ids``: take these objects (and ``camera``, ``symmetry_doc``) from the
  built-in definition ``base``.
* ``splits``: ``{"<split>": {"unseen": [obj_id, ...]}}``; the other objects are seen.
* ``seen_holdout``: ``{"frames_per_object": int, "seed": int}``, the real frames of each seen
  object held out for the seen test set (LINEMOD's 109).
* ``camera``: ``{"width": px, "height": px, "K": 3x3}``; the source images must have this size.
* ``crop``: ``{"method": "virtual_box", "box_side_mm": mm, "align_up": bool}`` or
  ``{"method": "bbox"}`` (the ground-truth box's square).
* Descriptive or used elsewhere: ``title``, ``doc``, ``source``, ``symmetry_doc``,
  ``templates``, ``metric`` (``min_visib_fract`` for T-LESS), ``test_only``, ``test_list``,
  ``material``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

_KEYS = {"name", "title", "doc", "source", "base", "objects", "object_ids", "symmetry_doc",
         "splits", "seen_holdout", "camera", "crop", "templates", "metric", "test_only",
         "test_list", "material"}


def definitions_dir() -> Path:
    """The folder of the built-in definitions: this package's data (``TEMPLATE_POSE_DATASETS``
    overrides it)."""
    env = os.environ.get("TEMPLATE_POSE_DATASETS")
    return Path(env) if env else Path(str(resources.files(__name__)))


def data_file(name: str) -> Path:
    """The path of one shipped JSON file of this package, e.g. ``training_objects.json``;
    raises ``ValueError`` naming the known files when there is none of that name."""
    path = Path(str(resources.files(__name__).joinpath(name)))
    if not path.is_file():
        known = sorted(p.name for p in path.parent.glob("*.json"))
        raise ValueError(f"posekit.datasets has no {name!r}; known: {known}")
    return path


def load_json(name: str) -> dict:
    """One shipped JSON file of this package, parsed (``data_file``)."""
    return json.loads(data_file(name).read_text())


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

    def object_fields(self, obj_id: int, **overrides) -> dict:
        """The keyword arguments of ``template_bank.ObjectInfo`` from the definition (mesh
        checksum etc. given by the caller): ``ObjectInfo(**d.object_fields(i))``."""
        obj = self.objects[int(obj_id)]
        values = {"obj_id": obj_id, "name": obj.get("name", f"obj_{obj_id:06d}"),
                  "diameter_mm": obj.get("diameter_mm", 0.0),
                  "symmetry": obj.get("symmetry", {})}
        return {**values, **overrides}

    def __getitem__(self, key: str):
        return self.raw[key]


def load_dataset_def(name: str) -> DatasetDef:
    """Load the built-in ``posekit/datasets/<name>.json``; raises ``ValueError`` naming the file."""
    path = definitions_dir() / f"{name}.json"
    if not path.is_file():
        known = sorted(p.stem for p in definitions_dir().glob("*.json"))
        raise ValueError(f"no dataset definition {name!r} ({path}); known: {known}")
    return _parse(path)


def load_definition_file(path: str | os.PathLike) -> DatasetDef:
    """Load a user's definition file (the format of the module docstring); raises
    ``ValueError`` naming the file when it is missing, not JSON or not a valid definition. A
    ``base`` names a built-in definition."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: definition file not found")
    return _parse(path)


def _read(path: Path) -> dict:
    try:
        raw = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: a dataset definition is a JSON object, got "
                         f"{type(raw).__name__}")
    unknown = set(raw) - _KEYS
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)} (known: {sorted(_KEYS)})")
    if not isinstance(raw.get("name"), str) or not raw["name"]:
        raise ValueError(f"{path}: 'name' (a non-empty string) is required")
    return raw


def _objects(raw: dict, base: DatasetDef | None, path: Path) -> tuple[dict, dict[int, dict]]:
    """(raw with the base's camera / symmetry_doc merged in, objects by id)."""
    if base is not None:
        raw = {**{k: v for k, v in base.raw.items() if k in ("camera", "symmetry_doc")}, **raw}
        missing = sorted({_as_id(i) for i in raw.get("object_ids", [])} - set(base.objects))
        if "object_ids" not in raw or missing:
            raise ValueError(f"{path}: 'base' needs 'object_ids' among {base.name}'s objects"
                             + (f" (unknown: {missing})" if missing else ""))
        return raw, {_as_id(i): base.objects[_as_id(i)] for i in raw["object_ids"]}
    if not isinstance(raw.get("objects"), list) or not raw["objects"]:
        raise ValueError(f"{path}: 'objects' (a non-empty list of {{\"obj_id\": ...}}) is "
                         f"required without 'base'")
    objects = {_as_id(o["obj_id"]): o for o in raw["objects"]}
    if len(objects) != len(raw["objects"]):
        raise ValueError(f"{path}: duplicate obj_id")
    return raw, objects


def _as_id(value) -> int:
    try:
        return int(value)
    except ValueError:
        raise TypeError(f"object id {value!r} is not an integer") from None


def _parse(path: Path) -> DatasetDef:
    raw = _read(path)
    try:
        base = load_dataset_def(raw["base"]) if "base" in raw else None
    except ValueError as err:
        raise ValueError(f"{path}: 'base': {err}") from None
    try:
        raw, objects = _objects(raw, base, path)
        splits = {k: [_as_id(i) for i in v["unseen"]] for k, v in raw.get("splits", {}).items()}
    except (KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"{path}: malformed definition ({type(err).__name__}: {err})") from None
    for split, ids in splits.items():
        missing = set(ids) - set(objects)
        if missing:
            raise ValueError(f"{path}: split {split!r} names unknown objects {sorted(missing)}")
    return DatasetDef(raw["name"], objects, splits, raw)
