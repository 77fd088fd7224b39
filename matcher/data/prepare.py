"""``python -m matcher.prepare``: turn a BOP dataset folder into a query-set bank (protocol or any).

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

Any other BOP dataset (e.g. YCB-V, ``ycbv_base.zip``, ``ycbv_models.zip``,
``ycbv_test_bop19.zip`` -> ``/data/bop/ycbv``) has no protocol here: ``--dataset bop`` takes
the objects of ``ROOT/models/models_info.json`` and every annotated instance of every scene of
the split folder, or only the instances of a BOP target list, cropped as LINEMOD (``--crop
virtual``, ``--box-side-mm``) or T-LESS (``--crop bbox``) (``matcher.data.bop_plan``)::

    python -m matcher.prepare --dataset bop --root /data/bop/ycbv --split-dir test \\
        --targets /data/bop/ycbv/test_targets_bop19.json --crop bbox --size 224 \\
        --out ycbv_bop19_224.h5

A dataset definition of your own (objects, splits, symmetries, camera, crop; the format of
``posekit/datasets/lm.json``, described in ``posekit/datasets/__init__.py``) replaces
``--dataset``: a
``name`` of lm, lmo or tless keeps that protocol, any other the generic one
(``matcher.data.protocols.definition_test_set``)::

    python -m matcher.prepare --definition my_lm.json --root /data/bop/lm --split mysplit \\
        --test-set unseen --size 224 --out my_lm_unseen_224.h5

What is written
---------------
A ``queries`` bank (``template_bank/SCHEMA.md``): one row per ground-truth instance of the
protocol's test set (``matcher.data.protocols``), grouped by object, with the crop (``rgb``,
``mask``, ``mask_visib``, optional ``depth``), the pose and ``K`` of the crop camera, the viewing
direction, ``visib_fract``, the BOP ids and ``crop_flags``; the objects table carries the dataset's
names, ``models_info`` diameters, the protocol's symmetries (``bop``: ``models_info``'s) and the
model checksums. ``/meta/config`` records every option (``dataset``: the protocol, ``bop`` or the
definition's name; ``definition``: a user's file and its sha256; root, split folder, crop and box
side) and where each mask came from. The file is written to ``OUT.partial`` and renamed only
once it is complete and valid; on any error the partial file is removed and the exit status is 2
(bad input, the message names the file or the option; also for a bad command line); 130 when
interrupted.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from matcher.data.bop import BopScene, find_models_dir, model_path
from matcher.data.bop_plan import (
    PrepareError,
    Selection,
    bop_selection,
    checked,
    crop_config,
    crop_spec,
    object_table,
    preflight,
)
from matcher.data.protocols import (
    TARGETS_FILE,
    QueryRecord,
    lm_train_set,
    protocol_records,
    split_dir_of,
)
from matcher.data.query_rows import CropSpec, FrameCheck, make_query_row
from posekit.bop.io import read_ply
from posekit.datasets import DatasetDef, load_dataset_def, load_definition_file
from template_bank import BankWriter, ObjectInfo
from template_bank.h5util import sha256_file
from template_bank.inputs import refuse_input_out
from template_bank.writer import partial_path

PRODUCER = "matcher.prepare 0.1.0"
DATASETS = ("lm", "lmo", "tless", "bop")
PROTOCOLS = ("lm", "lmo", "tless")
__all__ = ["PrepareError", "Plan", "make_plan", "prepare", "summary", "write_plan"]


@dataclass
class Plan:
    """Everything decided before the first row is written."""

    definition: DatasetDef
    records: list[QueryRecord]
    objects: list[ObjectInfo]
    spec: CropSpec
    expected: FrameCheck | None
    split_path: Path
    models_dir: Path
    with_depth: bool
    config: dict
    meshes_needed: set = field(default_factory=set)


def _parse_ids(text: str | None) -> list[int] | None:
    if not text:
        return None
    try:
        return sorted({int(v) for v in text.split(",") if v.strip()})
    except ValueError:
        raise PrepareError(f"--obj-ids {text!r}: expected comma-separated integers") from None


def min_visib_of(defn: DatasetDef, args) -> float | None:
    """The visibility rule: T-LESS evaluates instances with visib_fract >= 0.1 (BOP'19, the
    paper; ``posekit/datasets/tless.json`` metric); LINEMOD and O-LM keep every instance."""
    if defn.name != "tless":
        if args.min_visib is not None:
            raise PrepareError(f"--min-visib applies to tless; {defn.name} keeps every instance")
        return None
    if args.min_visib is not None:
        return float(args.min_visib)
    return float(defn.raw.get("metric", {}).get("min_visib_fract", 0.0))


def _records(defn: DatasetDef, args, split: str | None, test_set: str, obj_ids,
             stats: dict | None = None) -> list[QueryRecord]:
    where = f"the {{}} of {defn.name} {split} under {args.root}"
    options = {"obj_ids": obj_ids, "split_dir": args.split_dir, "definition": defn}
    if defn.name == "tless":
        options.update(targets_path=args.targets, min_visib_fract=min_visib_of(defn, args),
                       stats=stats)
    elif args.targets is not None and defn.name == "lm":
        raise PrepareError("--targets: the lm protocol takes every frame (seen holdout, unseen "
                           "objects); it applies to lmo, tless, bop and other definitions")
    elif args.targets is not None:
        options["targets_path"] = args.targets
    if args.train:
        if "seen_holdout" not in defn.raw or split is None:
            raise PrepareError(f"--train: only lm (a definition with splits and a "
                               f"seen_holdout) has a training side (the seen objects' frames "
                               f"outside the holdout); {defn.name} is test data only")
        records = lm_train_set(args.root, split, obj_ids=obj_ids, split_dir=args.split_dir,
                               definition=defn)
        return checked(records, obj_ids, where.format("training side"))
    try:
        records = protocol_records(defn.name, args.root, split, test_set, **options)
    except ValueError as err:
        raise PrepareError(f"{defn.name} {split} {test_set} test set under {args.root}: "
                           f"{err}") from None
    return checked(records, obj_ids, where.format(f"{test_set} test set"))


def _definition(args) -> DatasetDef:
    if args.definition is not None:
        return load_definition_file(args.definition)
    return load_dataset_def(args.dataset)


def _split_of(defn: DatasetDef, args) -> tuple[str | None, str]:
    """(split, test set); a definition without splits has neither (every object is tested)."""
    if not defn.splits:
        if args.split or args.test_set not in (None, "all"):
            raise PrepareError(f"{args.definition or defn.name}: the definition has no splits "
                               f"(drop --split and --test-set: every object is tested)")
        return None, "all"
    split = args.split or (next(iter(defn.splits)) if len(defn.splits) == 1 else None)
    if split not in defn.splits:
        given = f"--split {args.split!r}" if args.split else "--split is required"
        raise PrepareError(f"{given}: {defn.name} has splits {sorted(defn.splits)}")
    return split, args.test_set or "unseen"


def _protocol_selection(args, obj_ids: list[int] | None) -> Selection:
    """A built-in dataset (its protocol) or a user's definition file (module docstring)."""
    defn = _definition(args)
    where = str(args.definition or defn.name)
    if args.crop is not None:
        raise PrepareError(f"--crop applies to --dataset bop; {where} crops as its definition "
                           f"says")
    split, test_set = _split_of(defn, args)
    unknown = sorted(set(obj_ids or []) - set(defn.object_ids))
    if unknown:
        raise PrepareError(f"--obj-ids: {unknown} are not {defn.name} objects "
                           f"({defn.object_ids})")
    if "crop" not in defn.raw:
        raise PrepareError(f"{where}: the definition has no 'crop' (see posekit/datasets/lm.json)")
    spec = crop_spec(defn["crop"], args.box_side_mm, args.size, where)
    stats: dict = {}
    records = _records(defn, args, split, test_set, obj_ids, stats)
    cam = defn.raw.get("camera")
    expected = FrameCheck(int(cam["height"]), int(cam["width"])) if cam else None
    symmetry = {"tless": "models_info", "lm": "definition", "lmo": "definition"}.get(
        defn.name, "definition, else models_info")  # T-LESS: BOP's; LM: the paper's protocol
    config = {
        "dataset": defn.name, "split": split,
        "test_set": None if args.train else test_set,
        "train_side": "seen objects' frames outside the holdout" if args.train else None,
        "targets": str(args.targets) if args.targets else None,
        "min_visib_fract": min_visib_of(defn, args),
        "visib_filtered": stats.get("visib_filtered", 0),
        "holdout": defn.raw.get("seen_holdout") if defn.name == "lm" else None,
    }
    return Selection(defn, records, spec, expected,
                     split_dir_of(defn.name, args.root, args.split_dir), symmetry, config)


def _models_dir(args) -> Path:
    models_dir = args.models or find_models_dir(args.root)
    if models_dir is None or not (Path(models_dir) / "models_info.json").is_file():
        raise PrepareError(f"no models_info.json in {models_dir or args.root / 'models'} (nor "
                           f"models_cad, models_eval); pass --models")
    return Path(models_dir)


def make_plan(args) -> Plan:
    """Resolve the options, list the records and check the inputs (nothing is written)."""
    if not args.root.is_dir():
        raise PrepareError(f"--root {args.root}: folder not found (download the BOP dataset from "
                           f"https://bop.felk.cvut.cz/datasets/)")
    if args.size < 8:
        raise PrepareError(f"--size {args.size}: too small")
    models_dir = _models_dir(args)
    obj_ids = _parse_ids(args.obj_ids)
    if args.dataset == "bop":
        sel = bop_selection(args, models_dir, obj_ids)
    else:
        sel = _protocol_selection(args, obj_ids)
    records = sel.records
    objects = object_table(sel.definition, models_dir, sorted({r.obj_id for r in records}),
                           sel.symmetry)
    scenes = {s: BopScene(sel.split_path, s) for s in sorted({r.scene_id for r in records})}
    with_depth, render, sources = preflight(scenes, records, sel.expected, models_dir,
                                            args.depth)
    config = {
        **sel.config, "size_px": args.size,
        # test sets are never trained on (matcher.train refuses purpose=test)
        "purpose": "training" if args.train else "test",
        "definition": ({"path": str(args.definition.resolve()),
                        "sha256": sha256_file(args.definition)} if args.definition else None),
        "root": str(args.root.resolve()), "split_dir": str(sel.split_path.resolve()),
        "models_dir": str(models_dir.resolve()), "obj_ids": [o.obj_id for o in objects],
        "crop": crop_config(sel.spec),
        "mask_sources": sources, "depth": with_depth, "num_rows": len(records),
        "records_sha256": hashlib.sha256(repr([tuple(r) for r in records]).encode()).hexdigest(),
    }
    return Plan(sel.definition, records, objects, sel.spec, sel.expected, sel.split_path,
                models_dir, with_depth, config, render)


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


def plan_inputs(args, plan: Plan) -> list[tuple[str, Path | None]]:
    """Every file (or scene folder) prepare reads: an ``--out`` among them is refused."""
    scenes = sorted({r.scene_id for r in plan.records})
    return [("--definition", args.definition), ("--targets", args.targets),
            ("the BOP target list", args.root / TARGETS_FILE),
            ("models_info.json", plan.models_dir / "models_info.json"),
            *[(f"the model of obj {o.obj_id}", model_path(plan.models_dir, o.obj_id))
              for o in plan.objects],
            *[(f"scene {s}", plan.split_path / f"{s:06d}") for s in scenes]]


def prepare(args) -> tuple[Path, Plan]:
    """The query bank of the parsed ``matcher.prepare`` arguments (``matcher.data.cli``):
    every input checked (``PrepareError`` and the readers' errors name the file), then
    written; returns its path and the plan."""
    if args.out.exists() and not args.overwrite:
        raise PrepareError(f"{args.out}: exists; pass --overwrite to replace it")
    if not args.out.parent.is_dir():
        raise PrepareError(f"{args.out}: output folder {args.out.parent} does not exist")
    plan = make_plan(args)
    refuse_input_out(args.out, plan_inputs(args, plan), PrepareError)
    path = write_plan(plan, args.out, overwrite=args.overwrite, batch=max(args.batch, 1),
                      progress=not args.quiet)
    return path, plan


def summary(path: Path, plan: Plan) -> str:
    """What was written, as the command prints it."""
    counts = Counter(r.obj_id for r in plan.records)
    lines = [f"wrote {path}: {len(plan.records)} queries "
             f"({', '.join(f'obj {k}: {v}' for k, v in sorted(counts.items()))}), "
             f"{plan.spec.size_px}x{plan.spec.size_px}, depth "
             f"{'yes' if plan.with_depth else 'no'}, purpose {plan.config['purpose']}"]
    if plan.config["min_visib_fract"]:
        lines.append(f"visibility rule: {plan.config['visib_filtered']} target instances with "
                     f"visib_fract < {plan.config['min_visib_fract']:g} are not evaluated")
    return "\n".join(lines)
