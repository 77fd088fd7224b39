"""The training object set (``posekit/datasets/training_objects.json``) and the guard that
keeps test objects out of training data (no bpy).

``--models training:all`` (or ``training:procedural``, ``training:builtin``, ``training:pip``,
or ``training:PATH.json``) names the set's objects; entries from pip packages that are not
installed (``optional: true``, e.g. ``pip install pybullet`` for ``pybullet_data``) are skipped
with a warning. Every id must be >= ``id_min`` (1000), so training ids never collide with
LINEMOD (1-15) or T-LESS (1-30) ids.

Test objects: meshes of the LINEMOD / Occlusion-LINEMOD / T-LESS models folders (BOP dataset
folders ``lm``, ``lmo``, ``tless``; the LINEMOD cat 6 and can 5 are the project's test objects)
are refused as training objects and in the query-scene mode (:func:`refuse_test_objects`).
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

from posekit.datasets import data_file

from ..errors import InputError
from .mesh_source import MeshSource

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_SET = data_file("training_objects.json")
TEST_DATASETS = ("lm", "lmo", "linemod", "tless")
GROUPS = {"all": None, "procedural": ("procedural",), "builtin": ("builtin",),
          "pip": ("pip",)}


def _package_dir(module: str) -> Path | None:
    """Folder of an installed package found by its spec, without importing it."""
    spec = importlib.util.find_spec(module)
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0])


def is_test_object(source: MeshSource) -> bool:
    """True for meshes of a LINEMOD / O-LM / T-LESS BOP models folder (test objects)."""
    if source.path is None:
        return False
    path = Path(source.path).resolve()
    return path.parent.name == "models" and path.parent.parent.name.lower() in TEST_DATASETS


def refuse_test_objects(sources: list[MeshSource], what: str = "training data") -> None:
    """InputError naming the first test object in ``sources``."""
    for s in sources:
        if is_test_object(s):
            raise InputError(f"{s.label} is a test object (LINEMOD / O-LM / T-LESS models "
                             f"folder): it must not be used for {what}; use --models "
                             f"training:all (posekit/datasets/training_objects.json)")


def load_set(path: Path = DEFAULT_SET) -> dict:
    try:
        data = json.loads(Path(path).read_text())
        objects = data["objects"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputError(f"{path}: not a readable training object set ({err})") from err
    id_min = int(data.get("id_min", 1000))
    ids = [int(o["obj_id"]) for o in objects]
    if len(set(ids)) != len(ids):
        raise InputError(f"{path}: duplicate obj_id in the training object set")
    low = [i for i in ids if i < id_min]
    if low:
        raise InputError(f"{path}: obj_id {low[0]} < {id_min}: training ids must not collide "
                         f"with LINEMOD / T-LESS ids")
    return data


def sources_of(data: dict, group: str = "all", base: Path = ROOT) -> list[MeshSource]:
    kinds = GROUPS[group]
    out = []
    for o in data["objects"]:
        kind = o["source"].split(":")[0]
        if kinds is not None and kind not in kinds:
            continue
        obj_id, name = int(o["obj_id"]), str(o["name"])
        if kind in ("procedural", "builtin"):
            out.append(MeshSource(obj_id, name, None, o["shape"], "mm", {}))
            continue
        if kind == "pip":
            folder = _package_dir(o["source"].split(":", 1)[1])
            if folder is None:
                print(f"warning: training object {obj_id} ({name}) skipped: "
                      f"{o['source'].split(':', 1)[1]} is not installed ({o.get('install')})",
                      file=sys.stderr)
                continue
            path = folder / o["file"]
        else:  # "file": a path relative to the repository
            path = base / o["file"]
        if not path.is_file():
            if o.get("optional"):
                print(f"warning: training object {obj_id} ({name}) skipped: no {path}",
                      file=sys.stderr)
                continue
            raise InputError(f"training object {obj_id} ({name}): no such file {path}")
        out.append(MeshSource(obj_id, name, path, None, o.get("units", "auto"), {},
                              bool(o.get("recenter", False)), float(o.get("mm_per_unit", 0.0)),
                              dict(o.get("appearance", {}))))
    refuse_test_objects(out)
    return out


def discover_training(models: str, obj_ids: list[int] | None = None) -> list[MeshSource]:
    """Sources of ``training:GROUP`` or ``training:PATH.json`` (filtered by ``obj_ids``)."""
    spec = models.split(":", 1)[1]
    if spec in GROUPS:
        sources = sources_of(load_set(DEFAULT_SET), spec)
    elif spec.endswith(".json"):
        sources = sources_of(load_set(Path(spec)), "all", Path(spec).resolve().parent)
    else:
        raise InputError(f"--models {models}: expected training:all, training:procedural, "
                         f"training:builtin, training:pip or training:PATH.json")
    if obj_ids is not None:
        have = {s.obj_id for s in sources}
        missing = [i for i in obj_ids if i not in have]
        if missing:
            raise InputError(f"--models {models}: no training object with id(s) {missing}; "
                             f"available: {sorted(have)}")
        sources = [s for s in sources if s.obj_id in obj_ids]
    if not sources:
        raise InputError(f"--models {models}: no objects")
    return sources
