"""``python -m matcher.prepare``: turn a BOP dataset folder into a query-set bank for a protocol.

Getting the data
----------------
Download the datasets in BOP format from https://bop.felk.cvut.cz/datasets/ and unpack each
into its own folder (the archives already contain the top folder ``lm/``, ``lmo/``,
``tless/``):

* LINEMOD: ``lm_base.zip``, ``lm_models.zip``, ``lm_test_all.zip`` -> ``/data/bop/lm`` with
  ``models/`` and ``test/000001 ... 000015`` (rgb, depth, mask, mask_visib, scene_*.json);
* Occlusion-LINEMOD: ``lmo_base.zip``, ``lmo_models.zip``, ``lmo_test_all.zip`` (all 1,214
  frames; ``lmo_test_bop19.zip`` holds the 200 BOP'19 frames) -> ``/data/bop/lmo``;
* T-LESS: ``tless_base.zip``, ``tless_models.zip``, ``tless_test_primesense_bop19.zip`` ->
  ``/data/bop/tless`` with ``models_cad/``, ``test_primesense/`` and
  ``test_targets_bop19.json``.

Then point ``--root`` at the dataset folder, e.g.::

    python -m matcher.prepare --dataset lm --root /data/bop/lm --split split1 \\
        --test-set unseen --size 224 --out lm_split1_unseen_224.h5
    python -m matcher.prepare --dataset lmo --root /data/bop/lmo --split split2 \\
        --test-set seen --size 64 --out lmo_split2_seen_64.h5
    python -m matcher.prepare --dataset tless --root /data/bop/tless --test-set unseen \\
        --size 224 --out tless_unseen_224.h5
    python -m template_bank validate lm_split1_unseen_224.h5

What is written
---------------
A ``queries`` bank (``template_bank/SCHEMA.md``): one row per ground-truth instance of the
protocol's test set (``matcher.data.protocols``), grouped by object, with the crop (``rgb``,
``mask``, ``mask_visib``, optional ``depth``), the pose and ``K`` of the crop camera, the viewing
direction, ``visib_fract``, the BOP ids and ``crop_flags``; the objects table carries the dataset's
names, ``models_info`` diameters, the protocol's symmetries and the model checksums.
``/meta/config`` records every option and where each mask came from. The file is written to
``OUT.partial`` and renamed only once it is complete and valid; on any error the partial file
is removed and the exit status is 2 (bad input, the message names the file; also for a bad
command line); 130 when interrupted.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from matcher.data.bop import BopScene, find_models_dir, model_path
from matcher.data.protocols import (
    TARGETS_FILE,
    QueryRecord,
    lm_train_set,
    protocol_records,
    split_dir_of,
)
from matcher.data.query_rows import CropSpec, FrameCheck, make_query_row
from template_bank import BankWriter, ObjectInfo
from template_bank.bop_io import BopFormatError, PlyError, read_models_info, read_ply
from template_bank.dataset_defs import DatasetDef, load_dataset_def
from template_bank.exceptions import BankError
from template_bank.writer import partial_path

PRODUCER = "matcher.prepare 0.1.0"
DATASETS = ("lm", "lmo", "tless")


class PrepareError(Exception):
    """A problem with the input data or the options; the message says what and where."""


@dataclass
class Plan:
    """Everything decided before the first row is written."""

    definition: DatasetDef
    records: list[QueryRecord]
    objects: list[ObjectInfo]
    spec: CropSpec
    expected: FrameCheck
    split_path: Path
    models_dir: Path
    with_depth: bool
    config: dict
    meshes_needed: set = field(default_factory=set)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m matcher.prepare",
        description="Convert a BOP dataset folder (download: https://bop.felk.cvut.cz/datasets/) "
                    "into a query-set bank of one protocol's test set.")
    p.add_argument("--dataset", "--protocol", dest="dataset", required=True, choices=DATASETS,
                   help="dataset definition and protocol: lm (LINEMOD), lmo (Occlusion-LINEMOD, "
                        "test only), tless (T-LESS BOP'19 test list)")
    p.add_argument("--root", required=True, type=Path,
                   help="the BOP dataset folder, e.g. /data/bop/lm")
    p.add_argument("--split", help="split1, split2 or split3 (lm, lmo); T-LESS has one split")
    p.add_argument("--test-set", choices=("seen", "unseen", "all"), default="unseen",
                   help="seen objects (LM: the 109-frame holdout per object), unseen objects, or "
                        "both (default: unseen)")
    p.add_argument("--train", action="store_true",
                   help="lm only: write the training side instead, the real frames of the "
                        "split's seen objects that are not in the 109-frame holdout (marked "
                        "purpose=training; every other output is a test set, which "
                        "matcher.train refuses)")
    p.add_argument("--size", type=int, default=224, help="crop side in pixels (64, 224)")
    p.add_argument("--out", required=True, type=Path, help="output bank (.h5)")
    p.add_argument("--obj-ids", help="comma-separated object ids to keep, e.g. 5,6")
    p.add_argument("--box-side-mm", type=float,
                   help="virtual box side for lm / lmo crops (default: the definition's, 200)")
    p.add_argument("--split-dir", help="split folder inside ROOT (default: test, or "
                                       "test_primesense for tless)")
    p.add_argument("--models", type=Path, help="folder with models_info.json and obj_*.ply "
                                               "(default: ROOT/models, models_cad or models_eval)")
    p.add_argument("--targets", type=Path,
                   help=f"BOP target list: tless default ROOT/{TARGETS_FILE}; for lmo it "
                        f"restricts the frames (e.g. the 200 BOP'19 images)")
    p.add_argument("--min-visib", type=float, default=None,
                   help="tless: keep instances with visib_fract >= this (default: the "
                        "definition's, 0.1 as BOP'19 and the paper; 0 keeps all)")
    p.add_argument("--depth", choices=("auto", "yes", "no"), default="auto",
                   help="store cropped depth: auto = when every frame has depth/ (default)")
    p.add_argument("--batch", type=int, default=32, help="rows per write batch")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _parse_ids(text: str | None) -> list[int] | None:
    if not text:
        return None
    try:
        return sorted({int(v) for v in text.split(",") if v.strip()})
    except ValueError:
        raise PrepareError(f"--obj-ids {text!r}: expected comma-separated integers") from None


def _crop_spec(defn: DatasetDef, args) -> CropSpec:
    crop = defn["crop"]
    if crop["method"] == "virtual_box":
        side = args.box_side_mm if args.box_side_mm is not None else crop["box_side_mm"]
        if not side > 0:
            raise PrepareError(f"--box-side-mm must be > 0, got {side}")
        return CropSpec("virtual_box", args.size, float(side), bool(crop.get("align_up", True)))
    if args.box_side_mm is not None:
        raise PrepareError(f"--box-side-mm applies to virtual-box crops; {defn.name} crops the "
                           f"mask's bounding box")
    return CropSpec("bbox", args.size)


def min_visib_of(defn: DatasetDef, args) -> float | None:
    """The visibility rule: T-LESS evaluates instances with visib_fract >= 0.1 (BOP'19, the
    paper; ``datasets/tless.json`` metric); LINEMOD and O-LM keep every instance."""
    if defn.name != "tless":
        if args.min_visib is not None:
            raise PrepareError(f"--min-visib applies to tless; {defn.name} keeps every instance")
        return None
    if args.min_visib is not None:
        return float(args.min_visib)
    return float(defn["metric"].get("min_visib_fract", 0.0))


def _records(defn: DatasetDef, args, split: str, obj_ids,
             stats: dict | None = None) -> list[QueryRecord]:
    options = {"obj_ids": obj_ids, "split_dir": args.split_dir}
    if defn.name == "tless":
        options.update(targets_path=args.targets, min_visib_fract=min_visib_of(defn, args),
                       stats=stats)
    elif defn.name == "lmo" and args.targets is not None:
        options["targets_path"] = args.targets
    if args.train:
        if defn.name != "lm":
            raise PrepareError(f"--train: only lm has a training side (the seen objects' frames "
                               f"outside the holdout); {defn.name} is test data only")
        options.pop("targets_path", None)
        records = lm_train_set(args.root, split, obj_ids=obj_ids, split_dir=args.split_dir,
                               definition=defn)
        return _checked(records, defn, args, split, obj_ids, "training side")
    try:
        records = protocol_records(defn.name, args.root, split, args.test_set, **options)
    except ValueError as err:
        raise PrepareError(f"{defn.name} {split} {args.test_set} test set under {args.root}: "
                           f"{err}") from None
    return _checked(records, defn, args, split, obj_ids, f"{args.test_set} test set")


def _checked(records, defn: DatasetDef, args, split: str, obj_ids, what: str):
    found = {r.obj_id for r in records}
    missing = sorted(set(obj_ids or []) - found)
    if missing:
        raise PrepareError(f"objects {missing} have no instance in the {what} of {defn.name} "
                           f"{split} under {args.root}")
    if not records:
        raise PrepareError(f"the {what} of {defn.name} {split} under {args.root} is empty")
    return records


def _symmetry(defn: DatasetDef, obj_id: int, info: dict) -> dict:
    if defn.name == "tless":  # BOP's own symmetries (models_info)
        return {k: info[k] for k in ("symmetries_continuous", "symmetries_discrete") if k in info}
    return defn.object_info(obj_id).symmetry  # the paper's protocol symmetry (eggbox, glue)


def _sha256(path: Path) -> str:
    if not path.is_file():
        return ""
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _objects(defn: DatasetDef, models_dir: Path, obj_ids: list[int]) -> list[ObjectInfo]:
    info_path = models_dir / "models_info.json"
    info = read_models_info(info_path)
    objects = []
    for obj_id in obj_ids:
        if obj_id not in info:
            raise PrepareError(f"{info_path}: object {obj_id} is absent (objects there: "
                               f"{sorted(info)})")
        objects.append(defn.object_info(
            obj_id, diameter_mm=float(info[obj_id]["diameter"]),
            symmetry=_symmetry(defn, obj_id, info[obj_id]),
            mesh_sha256=_sha256(model_path(models_dir, obj_id)), mesh_units="mm"))
    return objects


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            return image.size[1], image.size[0]
    except (UnidentifiedImageError, OSError) as err:
        raise PrepareError(f"{path}: unreadable image ({err})") from None


def _preflight(scenes: dict, records: list[QueryRecord], expected: FrameCheck,
               models_dir: Path, depth_option: str) -> tuple[bool, set, dict]:
    """Check that every file exists and every frame fits; returns (with_depth, objects whose
    masks must be rendered, counts of the mask sources)."""
    from matcher.data.query_rows import check_frame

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
            check_frame(_image_size(rgb), scene.frame_camera(rec.im_id).K, expected, str(rgb))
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
        if scene.depth_path(rec.im_id) is None:
            no_depth.append(rec)
    if depth_option == "yes" and no_depth:
        r = no_depth[0]
        raise PrepareError(f"--depth yes, but {scenes[r.scene_id].dir / 'depth'} has no image "
                           f"{r.im_id:06d} ({len(no_depth)} frames without depth)")
    with_depth = depth_option != "no" and not no_depth
    return with_depth, render, dict(sources)


def make_plan(args) -> Plan:
    """Resolve the options, list the records and check the inputs (nothing is written)."""
    defn = load_dataset_def(args.dataset)
    if not args.root.is_dir():
        raise PrepareError(f"--root {args.root}: folder not found (download the BOP dataset from "
                           f"https://bop.felk.cvut.cz/datasets/)")
    split = args.split or (next(iter(defn.splits)) if len(defn.splits) == 1 else None)
    if split not in defn.splits:
        given = f"--split {args.split!r}" if args.split else "--split is required"
        raise PrepareError(f"{given}: {defn.name} has splits {sorted(defn.splits)}")
    if args.size < 8:
        raise PrepareError(f"--size {args.size}: too small")
    models_dir = args.models or find_models_dir(args.root)
    if models_dir is None or not (Path(models_dir) / "models_info.json").is_file():
        raise PrepareError(f"no models_info.json in {models_dir or args.root / 'models'} (nor "
                           f"models_cad, models_eval); pass --models")
    obj_ids = _parse_ids(args.obj_ids)
    unknown = sorted(set(obj_ids or []) - set(defn.object_ids))
    if unknown:
        raise PrepareError(f"--obj-ids: {unknown} are not {defn.name} objects "
                           f"({defn.object_ids})")
    spec = _crop_spec(defn, args)
    stats: dict = {}
    records = _records(defn, args, split, obj_ids, stats)
    split_path = split_dir_of(defn.name, args.root, args.split_dir)
    objects = _objects(defn, Path(models_dir), sorted({r.obj_id for r in records}))
    cam = defn["camera"]
    expected = FrameCheck(int(cam["height"]), int(cam["width"]))
    scenes = {s: BopScene(split_path, s) for s in sorted({r.scene_id for r in records})}
    with_depth, render, sources = _preflight(scenes, records, expected, Path(models_dir),
                                             args.depth)
    config = {
        "dataset": defn.name, "split": split, "size_px": args.size,
        # test sets are never trained on (matcher.train refuses purpose=test)
        "purpose": "training" if args.train else "test",
        "test_set": None if args.train else args.test_set,
        "train_side": "seen objects' frames outside the holdout" if args.train else None,
        "root": str(args.root.resolve()), "split_dir": str(split_path.resolve()),
        "models_dir": str(Path(models_dir).resolve()), "obj_ids": [o.obj_id for o in objects],
        "crop": {"method": spec.method, "size_px": spec.size_px,
                 **({"box_side_mm": spec.box_side_mm, "align_up": spec.align_up}
                    if spec.method == "virtual_box" else {"bbox": "scene_gt_info bbox_obj"})},
        "targets": str(args.targets) if args.targets else None,
        "min_visib_fract": min_visib_of(defn, args),
        "visib_filtered": stats.get("visib_filtered", 0),
        "holdout": defn.raw.get("seen_holdout") if defn.name == "lm" else None,
        "mask_sources": sources, "depth": with_depth, "num_rows": len(records),
        "records_sha256": hashlib.sha256(repr([tuple(r) for r in records]).encode()).hexdigest(),
    }
    return Plan(defn, records, objects, spec, expected, split_path, Path(models_dir),
                with_depth, config, render)


def _stack(rows: list[dict]) -> dict[str, np.ndarray]:
    return {key: np.stack([np.asarray(r[key]) for r in rows]) for key in rows[0]}


def write_plan(plan: Plan, out: Path, *, overwrite: bool = False, batch: int = 32,
               progress: bool = True) -> Path:
    """Write the query bank; on failure remove ``OUT.partial`` and re-raise."""
    from tqdm import tqdm

    meshes = {i: read_ply(model_path(plan.models_dir, i)) for i in sorted(plan.meshes_needed)}
    scenes = {s: BopScene(plan.split_path, s) for s in sorted({r.scene_id for r in plan.records})}
    optional = ("depth",) if plan.with_depth else ()
    writer = BankWriter(out, "queries", (plan.spec.size_px, plan.spec.size_px),
                        config=plan.config, producer=PRODUCER, optional_fields=optional,
                        overwrite=overwrite)
    try:
        for obj in plan.objects:
            writer.add_object(obj)
        pending = []
        for rec in tqdm(plan.records, desc=f"{plan.definition.name} queries", unit="crop",
                        disable=not progress):
            pending.append(make_query_row(scenes[rec.scene_id], rec, plan.spec,
                                          expected=plan.expected, with_depth=plan.with_depth,
                                          mesh=meshes.get(rec.obj_id)))
            if len(pending) >= batch:
                writer.append(_stack(pending))
                pending = []
        if pending:
            writer.append(_stack(pending))
        return writer.close()
    except BaseException:
        writer.abort()
        partial_path(out).unlink(missing_ok=True)
        raise


def main(argv: list[str] | None = None) -> int:
    """Exit 0 done, 2 bad input or usage (the message names the file), 130 interrupted (the
    partial file is removed by ``write_plan``); the matcher commands' convention (guard.py)."""
    args = build_parser().parse_args(argv)
    try:
        if args.out.exists() and not args.overwrite:
            raise PrepareError(f"{args.out}: exists; pass --overwrite to replace it")
        if not args.out.parent.is_dir():
            raise PrepareError(f"{args.out}: output folder {args.out.parent} does not exist")
        plan = make_plan(args)
        path = write_plan(plan, args.out, overwrite=args.overwrite, batch=max(args.batch, 1),
                          progress=not args.quiet)
    except (PrepareError, BopFormatError, PlyError, BankError, ValueError, KeyError) as err:
        print(f"matcher.prepare: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"matcher.prepare: interrupted: nothing written to {args.out}", file=sys.stderr)
        return 130
    counts = Counter(r.obj_id for r in plan.records)
    print(f"wrote {path}: {len(plan.records)} queries "
          f"({', '.join(f'obj {k}: {v}' for k, v in sorted(counts.items()))}), "
          f"{plan.spec.size_px}x{plan.spec.size_px}, depth {'yes' if plan.with_depth else 'no'}, "
          f"purpose {plan.config['purpose']}")
    if plan.config["min_visib_fract"]:
        print(f"visibility rule: {plan.config['visib_filtered']} target instances with "
              f"visib_fract < {plan.config['min_visib_fract']:g} are not evaluated")
    return 0


if __name__ == "__main__":
    sys.exit(main())
