"""The paper's test sets on BOP folders: LINEMOD splits, the seen holdout, O-LM, T-LESS BOP'19.

A test set is a deterministic list of :class:`QueryRecord` ``(scene_id, im_id, inst_id,
obj_id)``, sorted by object and then by ``(scene_id, im_id, inst_id)`` (so that the rows of one
object are contiguous in a query bank). Only the JSON ground truth is read, never an image.

Protocols (Nguyen et al., CVPR 2022, Sec. 4.1 and Table 1; ``datasets/*.json``):

* LINEMOD (BOP ``lm``, split folder ``test``): 13 objects; each split names its unseen objects.
  *unseen LM* = every frame of the unseen objects; *seen LM* = the seen holdout, 109 frames per
  seen object (981 / 981 / 872 images for splits 1 / 2 / 3); the other frames of the seen
  objects train (:func:`lm_train_set`).
* Occlusion-LINEMOD (BOP ``lmo``, ``test``): test only. *seen / unseen O-LM* = every annotated
  instance of the split's seen / unseen O-LM objects (all frames; optionally restricted to a BOP
  target list such as the 200 images of ``test_targets_bop19.json``).
* T-LESS (BOP ``tless``, ``test_primesense``): the BOP'19 test list (``test_targets_bop19.json``,
  1,000 images); every ground-truth instance of each target object in its image, seen objects
  1-18 and unseen 19-30. The evaluation counts instances with ``visib_fract >= 0.1`` (stored per
  row); ``min_visib_fract`` filters here instead.
* A user's definition file of another name (``matcher.prepare --definition``):
  :func:`definition_test_set`, every instance of the split's objects (seen holdout and target
  list where given).

Seen holdout algorithm (the reference draws its 109 frames with pandas shuffles that cannot be
reproduced without its data frames, so we define our own, deterministic one): for each seen
object, sort its records by ``(scene_id, im_id, inst_id)``, draw
``numpy.random.default_rng([seed, obj_id]).permutation(n)`` with ``seed = 2022``, and hold out the
records at the first 109 positions of the permutation. Each object's draw depends only on its
own frames, so adding or removing other objects or splits never changes it.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from matcher.data.bop import BopScene, list_scene_ids, read_test_targets
from posekit.bop.io import BopFormatError
from posekit.datasets import DatasetDef, load_dataset_def

SPLIT_DIRS = {"lm": "test", "lmo": "test", "tless": "test_primesense"}
TARGETS_FILE = "test_targets_bop19.json"
TEST_SETS = ("seen", "unseen", "all")


class QueryRecord(NamedTuple):
    """One object instance in one image of a BOP split (``inst_id`` = index in scene_gt)."""

    scene_id: int
    im_id: int
    inst_id: int
    obj_id: int


def by_object(records: Iterable[QueryRecord]) -> list[QueryRecord]:
    """Records sorted by ``(obj_id, scene_id, im_id, inst_id)``, duplicates removed."""
    return sorted(set(records), key=lambda r: (r.obj_id, r.scene_id, r.im_id, r.inst_id))


def split_dir_of(dataset: str, root: Path, split_dir: str | None = None) -> Path:
    """The split folder of a BOP dataset folder: ``root/split_dir`` if given, else
    ``root/test_primesense`` for tless and ``root/test`` for any other dataset."""
    return Path(root) / (split_dir or SPLIT_DIRS.get(dataset, "test"))


def gt_records(split_dir: Path, obj_ids: Iterable[int] | None = None,
               scene_ids: Iterable[int] | None = None) -> list[QueryRecord]:
    """Every ground-truth instance of a split folder (of ``obj_ids`` / ``scene_ids`` if given).

    Raises :class:`BopFormatError` for a missing folder or a scene without ``scene_gt.json``.
    """
    wanted = None if obj_ids is None else {int(i) for i in obj_ids}
    scenes = list_scene_ids(split_dir) if scene_ids is None else sorted(scene_ids)
    records = []
    for scene_id in scenes:
        for im_id, instances in BopScene(split_dir, scene_id).gt.items():
            records += [QueryRecord(scene_id, im_id, i, g.obj_id) for i, g in enumerate(instances)
                        if wanted is None or g.obj_id in wanted]
    return by_object(records)


def split_holdout(records: Iterable[QueryRecord], obj_ids: Iterable[int],
                  frames_per_object: int = 109,
                  seed: int = 2022) -> tuple[list[QueryRecord], list[QueryRecord]]:
    """Hold out ``frames_per_object`` records of each object in ``obj_ids`` (module docstring).

    Returns
    -------
    held_out, rest : list of QueryRecord
        Both sorted by object; records of other objects are dropped.
    """
    held, rest = [], []
    for obj_id in sorted({int(i) for i in obj_ids}):
        mine = by_object(r for r in records if r.obj_id == obj_id)
        if len(mine) < frames_per_object:
            raise ValueError(f"object {obj_id} has {len(mine)} frames, fewer than the "
                             f"{frames_per_object} to hold out")
        order = np.random.default_rng([int(seed), obj_id]).permutation(len(mine))
        chosen = set(order[:frames_per_object].tolist())
        held += [r for i, r in enumerate(mine) if i in chosen]
        rest += [r for i, r in enumerate(mine) if i not in chosen]
    return held, rest


def _check_test_set(test_set: str) -> str:
    if test_set not in TEST_SETS:
        raise ValueError(f"test set {test_set!r} is not one of {TEST_SETS}")
    return test_set


def _restrict(ids: Iterable[int], obj_ids: Iterable[int] | None) -> list[int]:
    ids = {int(i) for i in ids}
    return sorted(ids if obj_ids is None else ids & {int(i) for i in obj_ids})


def _lm_holdout(root: Path, split: str, obj_ids, split_dir: str | None,
                definition: DatasetDef | None):
    lm = definition or load_dataset_def("lm")
    seen = _restrict(lm.seen(split), obj_ids)
    records = gt_records(split_dir_of("lm", root, split_dir), seen) if seen else []
    holdout = lm["seen_holdout"]
    return split_holdout(records, seen, int(holdout["frames_per_object"]), int(holdout["seed"]))


def lm_test_set(root: Path, split: str, test_set: str, *, obj_ids: Iterable[int] | None = None,
                split_dir: str | None = None,
                definition: DatasetDef | None = None) -> list[QueryRecord]:
    """LINEMOD test set of a split: ``seen`` (holdout), ``unseen`` (all frames) or ``all``.

    Parameters
    ----------
    root : Path
        BOP ``lm`` folder (holding ``test/``).
    split : str
        ``split1``, ``split2`` or ``split3``.
    test_set : str
        ``seen``, ``unseen`` or ``all`` (both).
    obj_ids : iterable of int, optional
        Keep only these objects (the holdout of an object does not depend on the others).
    """
    _check_test_set(test_set)
    lm = definition or load_dataset_def("lm")
    records = []
    if test_set in ("seen", "all"):
        records += _lm_holdout(root, split, obj_ids, split_dir, lm)[0]
    unseen = _restrict(lm.unseen(split), obj_ids)
    if test_set in ("unseen", "all") and unseen:
        records += gt_records(split_dir_of("lm", root, split_dir), unseen)
    return by_object(records)


def lm_train_set(root: Path, split: str, *, obj_ids: Iterable[int] | None = None,
                 split_dir: str | None = None,
                 definition: DatasetDef | None = None) -> list[QueryRecord]:
    """Real LINEMOD frames that train a split: the seen objects' frames minus the holdout."""
    return _lm_holdout(root, split, obj_ids, split_dir, definition)[1]


def _in_targets(records: list[QueryRecord], targets_path: Path) -> list[QueryRecord]:
    wanted = {(t["scene_id"], t["im_id"], t["obj_id"]) for t in read_test_targets(targets_path)}
    return [r for r in records if (r.scene_id, r.im_id, r.obj_id) in wanted]


def lmo_test_set(root: Path, split: str, test_set: str, *, obj_ids: Iterable[int] | None = None,
                 split_dir: str | None = None, targets_path: Path | None = None,
                 definition: DatasetDef | None = None) -> list[QueryRecord]:
    """Occlusion-LINEMOD test set of a split: every instance of the seen / unseen O-LM objects.

    Parameters
    ----------
    root : Path
        BOP ``lmo`` folder (holding ``test/``).
    split, test_set : str
        As :func:`lm_test_set`.
    targets_path : Path, optional
        A BOP target list restricting the images (e.g. ``test_targets_bop19.json``, 200 images).
    """
    _check_test_set(test_set)
    lmo = definition or load_dataset_def("lmo")
    ids = {"seen": lmo.seen(split), "unseen": lmo.unseen(split), "all": lmo.object_ids}[test_set]
    records = gt_records(split_dir_of("lmo", root, split_dir), _restrict(ids, obj_ids))
    return by_object(_in_targets(records, targets_path) if targets_path else records)


def tless_test_set(root: Path, test_set: str, *, obj_ids: Iterable[int] | None = None,
                   split_dir: str | None = None,
                   targets_path: Path | None = None, min_visib_fract: float = 0.0,
                   definition: DatasetDef | None = None,
                   stats: dict | None = None) -> list[QueryRecord]:
    """T-LESS BOP'19 test set: all instances of each target object in each target image.

    Parameters
    ----------
    root : Path
        BOP ``tless`` folder (holding ``test_primesense/`` and ``test_targets_bop19.json``).
    test_set : str
        ``seen`` (objects 1-18), ``unseen`` (19-30) or ``all``.
    targets_path : Path, optional
        Target list; default ``root/test_targets_bop19.json``.
    min_visib_fract : float
        Keep instances with ``scene_gt_info`` ``visib_fract`` at least this (0: keep all;
        BOP'19 and the paper evaluate T-LESS at 0.1, the definition's ``metric``).
    stats : dict, optional
        Receives ``visib_filtered``: the number of target instances below ``min_visib_fract``.
    """
    _check_test_set(test_set)
    tless = definition or load_dataset_def("tless")
    split = next(iter(tless.splits))
    ids = set(_restrict({"seen": tless.seen(split), "unseen": tless.unseen(split),
                         "all": tless.object_ids}[test_set], obj_ids))
    targets = read_test_targets(Path(targets_path or Path(root) / TARGETS_FILE))
    split_path = split_dir_of("tless", root, split_dir)
    scenes: dict[int, BopScene] = {}
    records, filtered = [], 0
    for t in targets:
        if t["obj_id"] not in ids:
            continue
        scene = scenes.setdefault(t["scene_id"], BopScene(split_path, t["scene_id"]))
        found = [i for i, g in enumerate(scene.gt.get(t["im_id"], [])) if g.obj_id == t["obj_id"]]
        if not found:
            raise BopFormatError(f"{scene.dir / 'scene_gt.json'}: target object {t['obj_id']} "
                                 f"is not in the ground truth of image {t['im_id']}")
        for inst_id in found:
            info = scene.instance_info(t["im_id"], inst_id) or {}
            if float(info.get("visib_fract", 1.0)) >= min_visib_fract:
                records.append(QueryRecord(t["scene_id"], t["im_id"], inst_id, t["obj_id"]))
            else:
                filtered += 1
    if stats is not None:
        stats["visib_filtered"] = filtered
    return by_object(records)


def definition_test_set(root: Path, split: str | None, test_set: str, *,
                        definition: DatasetDef, obj_ids: Iterable[int] | None = None,
                        split_dir: str | None = None,
                        targets_path: Path | None = None) -> list[QueryRecord]:
    """The generic test set of a user's definition (a ``name`` other than lm, lmo, tless).

    Unseen objects of ``split``: every ground-truth instance in the split folder (default
    ``root/test``). Seen objects: likewise, or, where the definition has ``seen_holdout``, only
    the held-out records (the LINEMOD rule, :func:`split_holdout`). ``all``: both. A definition
    without splits (``split=None``) tests every object (its records count as unseen).
    ``targets_path`` keeps the instances of the images and objects of a BOP target list (the O-LM
    rule); no visibility filter is applied.
    """
    _check_test_set(test_set)
    path = split_dir_of(definition.name, root, split_dir)
    unseen = definition.object_ids if split is None else definition.unseen(split)
    seen = [] if split is None else definition.seen(split)
    records = []
    if test_set in ("unseen", "all") and _restrict(unseen, obj_ids):
        records += gt_records(path, _restrict(unseen, obj_ids))
    seen = _restrict(seen, obj_ids)
    if test_set in ("seen", "all") and seen:
        mine, holdout = gt_records(path, seen), definition.raw.get("seen_holdout")
        if holdout:
            mine = split_holdout(mine, seen, int(holdout["frames_per_object"]),
                                 int(holdout["seed"]))[0]
        records += mine
    return by_object(_in_targets(records, targets_path) if targets_path else records)


def protocol_records(dataset: str, root: Path, split: str | None, test_set: str,
                     **options) -> list[QueryRecord]:
    """Dispatch to the test set of ``dataset`` (``lm``, ``lmo`` or ``tless``); any other name
    needs ``definition=`` and gets :func:`definition_test_set`."""
    if dataset == "lm":
        return lm_test_set(root, split, test_set, **options)
    if dataset == "lmo":
        return lmo_test_set(root, split, test_set, **options)
    if dataset == "tless":
        return tless_test_set(root, test_set, **options)
    if options.get("definition") is not None:
        return definition_test_set(root, split, test_set, **options)
    raise ValueError(f"unknown dataset {dataset!r}; expected one of {sorted(SPLIT_DIRS)} or a "
                     f"definition")
