"""Planning of ``matcher.prepare`` shared by every dataset, and ``--dataset bop``: any BOP folder.

``--dataset bop`` has no protocol (no seen / unseen splits): the objects are those of
``models*/models_info.json`` (``diameter`` in mm, an optional ``name``, else ``obj_000005``-style;
the symmetries are BOP's ``symmetries_continuous`` / ``symmetries_discrete`` where listed), and
every ground-truth instance of every scene of the split folder (default ``ROOT/test``) is a
query, or only the instances a BOP target list names (:func:`target_records`). The crop is
chosen by ``--crop``: ``virtual`` (the LINEMOD virtual-box crop, a square of ``--box-side-mm``,
default 200 mm, at the object origin, aligned with the object's up axis) or ``bbox`` (the T-LESS
square of the instance's ground-truth box, ``scene_gt_info`` ``bbox_obj`` else the mask's box).
``K`` is read per frame from ``scene_camera.json``; there is no expected image size.

The rest is shared with the protocols: :func:`crop_spec`, :func:`object_table` (the objects
table from ``models_info``) and :func:`preflight` (every file there, every frame fits). Every
error is a :class:`PrepareError` (or the readers' ``BopFormatError``) whose message names the
file or the option.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from matcher.data.bop import BopScene, model_path, read_test_targets
from matcher.data.images import read_hw
from matcher.data.protocols import QueryRecord, by_object, gt_records
from matcher.data.query_rows import CropSpec, FrameCheck, check_frame
from posekit.bop.io import BopFormatError, read_models_info
from posekit.datasets import DatasetDef
from template_bank import ObjectInfo
from template_bank.h5util import sha256_file
from template_bank.objects import SYMMETRY_KEYS

CROPS = {"virtual": {"method": "virtual_box", "box_side_mm": 200.0, "align_up": True},
         "bbox": {"method": "bbox"}}
DEFAULT_CROP = "virtual"


class PrepareError(Exception):
    """A problem with the input data or the options; the message says what and where."""


@dataclass
class Selection:
    """What a dataset (protocol or ``bop``) selects, before the shared checks.

    ``symmetry`` says where the objects' symmetries come from: ``"models_info"``,
    ``"definition"`` or ``"definition, else models_info"`` (:func:`object_table`);
    ``expected`` is the source image size, ``None`` for any; ``config`` holds the selection's
    own ``/meta/config`` entries.
    """

    definition: DatasetDef
    records: list[QueryRecord]
    spec: CropSpec
    expected: FrameCheck | None
    split_path: Path
    symmetry: str
    config: dict


def crop_spec(crop: dict, box_side_mm: float | None, size_px: int, where: str) -> CropSpec:
    """The crop of a definition's ``crop`` entry (``method`` ``virtual_box`` with
    ``box_side_mm`` (mm) and ``align_up``, or ``bbox``); ``box_side_mm`` overrides the side of a
    virtual box and is refused for a bbox crop. ``where`` names the source in messages."""
    method = crop.get("method") if isinstance(crop, dict) else None
    if method == "virtual_box":
        side = crop.get("box_side_mm", 200.0) if box_side_mm is None else box_side_mm
        if not float(side) > 0:
            raise PrepareError(f"--box-side-mm must be > 0, got {side}")
        return CropSpec("virtual_box", size_px, float(side), bool(crop.get("align_up", True)))
    if method != "bbox":
        raise PrepareError(f"{where}: crop method {method!r} is not 'virtual_box' or 'bbox'")
    if box_side_mm is not None:
        raise PrepareError(f"--box-side-mm applies to virtual-box crops; {where} crops the "
                           f"ground-truth bounding box")
    return CropSpec("bbox", size_px)


def crop_config(spec: CropSpec) -> dict:
    """The ``crop`` entry of ``/meta/config``."""
    extra = ({"box_side_mm": spec.box_side_mm, "align_up": spec.align_up}
             if spec.method == "virtual_box" else {"bbox": "scene_gt_info bbox_obj"})
    return {"method": spec.method, "size_px": spec.size_px, **extra}


def models_symmetry(info: dict) -> dict:
    """BOP's symmetries of one ``models_info`` entry (``{}`` when it lists none)."""
    return {k: info[k] for k in SYMMETRY_KEYS if k in info}


def bop_definition(models_info: dict[int, dict], crop: dict) -> DatasetDef:
    """A definition named ``bop`` from ``models_info`` (obj id -> entry with ``diameter`` mm):
    its objects, no splits, no camera, the given ``crop`` entry."""
    objects = {}
    for obj_id, info in sorted(models_info.items()):
        obj = {"obj_id": obj_id, "diameter_mm": float(info["diameter"]),
               "symmetry": models_symmetry(info)}
        if isinstance(info.get("name"), str) and info["name"]:
            obj["name"] = info["name"]
        objects[obj_id] = obj
    raw = {"name": "bop", "doc": "any BOP dataset: the objects of models_info.json, no splits",
           "crop": crop}
    return DatasetDef("bop", objects, {}, raw)


def _chosen(scene: BopScene, im_id: int, found: list[int], count: int, targets: Path):
    """The ``count`` most visible of the instances ``found`` (``visib_fract``, then inst_id)."""
    if scene.gt_info is None:
        raise BopFormatError(f"{targets}: scene {scene.scene_id} image {im_id} lists {count} of "
                             f"{len(found)} instances and {scene.dir / 'scene_gt_info.json'} is "
                             f"missing: cannot tell which")
    visib = {i: float(scene.instance_info(im_id, i).get("visib_fract", 0.0)) for i in found}
    return sorted(sorted(found, key=lambda i: (-visib[i], i))[:count])


def target_records(split_path: Path, targets_path: Path,
                   obj_ids: list[int] | None = None) -> list[QueryRecord]:
    """The instances a BOP target list names (``test_targets_bop19.json`` form: a list of
    ``{scene_id, im_id, obj_id, inst_count}``): for each target the ``inst_count`` instances of
    ``obj_id`` in that image, the most visible ones when the image has more (BOP counts the
    instances with ``visib_fract >= 0.1``). Raises ``BopFormatError`` naming the target file when
    an image has fewer instances than listed. Sorted by object (:func:`by_object`)."""
    records, scenes = [], {}
    for t in read_test_targets(targets_path):
        if obj_ids is not None and t["obj_id"] not in obj_ids:
            continue
        scene = scenes.setdefault(t["scene_id"], BopScene(split_path, t["scene_id"]))
        found = [i for i, g in enumerate(scene.gt.get(t["im_id"], []))
                 if g.obj_id == t["obj_id"]]
        if len(found) < t["inst_count"]:
            raise BopFormatError(f"{targets_path}: scene {t['scene_id']} image {t['im_id']} "
                                 f"lists {t['inst_count']} instances of object {t['obj_id']}, "
                                 f"{scene.dir / 'scene_gt.json'} has {len(found)}")
        if len(found) > t["inst_count"]:
            found = _chosen(scene, t["im_id"], found, t["inst_count"], targets_path)
        records += [QueryRecord(t["scene_id"], t["im_id"], i, t["obj_id"]) for i in found]
    return by_object(records)


def _refuse_protocol_options(args) -> None:
    given = [name for name, value in (("--split", args.split), ("--test-set", args.test_set),
                                      ("--train", args.train or None),
                                      ("--min-visib", args.min_visib)) if value is not None]
    if given:
        raise PrepareError(f"{', '.join(given)}: the bop dataset has no protocol (no splits, "
                           f"every instance or --targets); use --dataset lm|lmo|tless or "
                           f"--definition")


def checked(records: list[QueryRecord], obj_ids: list[int] | None, what: str) -> list:
    """``records``, or a :class:`PrepareError` when empty or an asked object has none."""
    missing = sorted(set(obj_ids or []) - {r.obj_id for r in records})
    if missing:
        raise PrepareError(f"objects {missing} have no instance in {what}")
    if not records:
        raise PrepareError(f"{what} is empty")
    return records


def bop_selection(args, models_dir: Path, obj_ids: list[int] | None) -> Selection:
    """``--dataset bop``: every instance of ``args.split_dir`` (default ``test``) or the
    ``--targets`` instances, cropped by ``--crop`` (module docstring)."""
    _refuse_protocol_options(args)
    crop = args.crop or DEFAULT_CROP
    if crop not in CROPS:
        raise PrepareError(f"--crop {crop!r}: expected one of {', '.join(CROPS)}")
    spec = crop_spec(CROPS[crop], args.box_side_mm, args.size, f"--crop {crop}")
    info_path = Path(models_dir) / "models_info.json"
    defn = bop_definition(read_models_info(info_path), CROPS[crop])
    unknown = sorted(set(obj_ids or []) - set(defn.object_ids))
    if unknown:
        raise PrepareError(f"--obj-ids: {unknown} are not in {info_path} ({defn.object_ids})")
    split_path = Path(args.root) / (args.split_dir or "test")
    if args.targets is not None:
        records = target_records(split_path, args.targets, obj_ids)
        what = f"the targets {args.targets} under {split_path}"
    else:
        records, what = gt_records(split_path, obj_ids), f"the ground truth of {split_path}"
    config = {"dataset": "bop", "split": None, "test_set": None, "train_side": None,
              "holdout": None, "targets": str(args.targets) if args.targets else None,
              "min_visib_fract": None, "visib_filtered": 0}
    return Selection(defn, checked(records, obj_ids, what), spec, None, split_path,
                     "models_info", config)


def _symmetry(source: str, defn: DatasetDef, obj_id: int, info: dict) -> dict:
    if source == "models_info" or (source == "definition, else models_info"
                                   and "symmetry" not in defn.objects[obj_id]):
        return models_symmetry(info)
    return defn.objects[obj_id].get("symmetry", {})


def _sha256(path: Path) -> str:
    return sha256_file(path) if path.is_file() else ""


def object_table(defn: DatasetDef, models_dir: Path, obj_ids: list[int],
                 symmetry: str) -> list[ObjectInfo]:
    """The objects table: names from the definition, diameters (mm) from ``models_info.json``,
    symmetries as ``symmetry`` says (:class:`Selection`), model checksums (``""`` without one)."""
    info_path = Path(models_dir) / "models_info.json"
    info = read_models_info(info_path)
    objects = []
    for obj_id in obj_ids:
        if obj_id not in info:
            raise PrepareError(f"{info_path}: object {obj_id} is absent (objects there: "
                               f"{sorted(info)})")
        objects.append(ObjectInfo(**defn.object_fields(
            obj_id, diameter_mm=float(info[obj_id]["diameter"]),
            symmetry=_symmetry(symmetry, defn, obj_id, info[obj_id]),
            mesh_sha256=_sha256(model_path(models_dir, obj_id)), mesh_units="mm")))
    return objects


def _mask_sources(scene: BopScene, rec: QueryRecord, models_dir: Path, sources: Counter,
                  render: set) -> None:
    if scene.mask_path(rec.im_id, rec.inst_id) is not None:
        sources["mask: BOP mask/"] += 1
    elif model_path(models_dir, rec.obj_id).is_file():
        sources["mask: CAD model silhouette at the GT pose (mask/ missing)"] += 1
        render.add(rec.obj_id)
    else:
        raise PrepareError(f"{scene.dir / 'mask'}: no {rec.im_id:06d}_{rec.inst_id:06d}.png "
                           f"and no model {model_path(models_dir, rec.obj_id)} to render it")
    if scene.mask_path(rec.im_id, rec.inst_id, visible=True) is not None:
        sources["mask_visib: BOP mask_visib/"] += 1
    elif not scene.has_folder("mask_visib"):
        sources["mask_visib: the full mask (dataset has no mask_visib/)"] += 1
    else:
        raise PrepareError(f"{scene.dir / 'mask_visib'}: no "
                           f"{rec.im_id:06d}_{rec.inst_id:06d}.png")


def preflight(scenes: dict[int, BopScene], records: list[QueryRecord],
              expected: FrameCheck | None, models_dir: Path,
              depth_option: str) -> tuple[bool, set, dict]:
    """Check that every file exists and every frame fits its K (and ``expected`` size); returns
    (with_depth, objects whose masks must be rendered, counts of the mask sources)."""
    sources: Counter = Counter()
    render, no_depth, seen_images = set(), [], set()
    for rec in records:
        scene = scenes[rec.scene_id]
        scene.instance(rec.im_id, rec.inst_id)
        rgb = scene.rgb_path(rec.im_id)
        if rgb is None:
            raise PrepareError(f"{scene.dir / 'rgb'}: no image {rec.im_id:06d} (scene "
                               f"{rec.scene_id})")
        if (rec.scene_id, rec.im_id) not in seen_images:
            seen_images.add((rec.scene_id, rec.im_id))
            check_frame(read_hw(rgb, PrepareError), scene.frame_camera(rec.im_id).K, expected,
                        str(rgb))
        _mask_sources(scene, rec, Path(models_dir), sources, render)
        if scene.depth_path(rec.im_id) is None:
            no_depth.append(rec)
    if depth_option == "yes" and no_depth:
        r = no_depth[0]
        raise PrepareError(f"--depth yes, but {scenes[r.scene_id].dir / 'depth'} has no image "
                           f"{r.im_id:06d} ({len(no_depth)} frames without depth)")
    return depth_option != "no" and not no_depth, render, dict(sources)
