"""The paper's test sets (Table 1) on synthetic BOP folders, and T-LESS on the real BOP'19 GT."""

from __future__ import annotations

import csv
import json
from collections import Counter, defaultdict

import pytest
from bopgen import fake_lm, fake_lmo, gt_entry, write_scene

from matcher.data.protocols import (
    QueryRecord,
    by_object,
    gt_records,
    lm_test_set,
    lm_train_set,
    lmo_test_set,
    protocol_records,
    split_holdout,
    tless_test_set,
)
from posekit.bop.io import BopFormatError
from posekit.datasets import load_dataset_def

SPLITS = ("split1", "split2", "split3")
# Table 1 of the paper: training, seen LM, seen O-LM, unseen LM, unseen O-LM per split.
TABLE1 = {"split1": (9954, 981, 6832, 4848, 2377), "split2": (9928, 981, 4490, 4874, 4719),
          "split3": (8850, 872, 7096, 6061, 2113)}
# Frames per LINEMOD object and instances per O-LM object chosen to have Table 1's sums (the
# split totals are all the table fixes; BOP's per-object counts differ by a few frames).
LM_FRAMES = {1: 1212, 2: 1212, 4: 1212, 5: 1212, 6: 1218, 8: 1218, 9: 1219, 10: 1219,
             11: 1212, 12: 1212, 13: 1212, 14: 1212, 15: 1213}
LMO_INSTANCES = {1: 1188, 5: 1189, 6: 1179, 8: 1180, 9: 1180, 10: 1180, 11: 1056, 12: 1057}


@pytest.fixture(scope="module")
def lm_root(tmp_path_factory):
    return fake_lm(tmp_path_factory.mktemp("bop") / "lm", LM_FRAMES)


@pytest.fixture(scope="module")
def lm_all(lm_root):
    return set(gt_records(lm_root / "test"))


@pytest.fixture(scope="module")
def lmo_root(tmp_path_factory):
    return fake_lmo(tmp_path_factory.mktemp("bop") / "lmo", LMO_INSTANCES)


@pytest.mark.parametrize("split", SPLITS)
def test_linemod_sets_reproduce_table1(lm_root, lm_all, split):
    train, seen, _, unseen, _ = TABLE1[split]
    lm = load_dataset_def("lm")
    held = lm_test_set(lm_root, split, "seen")
    assert len(held) == seen
    assert Counter(r.obj_id for r in held) == {i: 109 for i in lm.seen(split)}
    test_unseen = lm_test_set(lm_root, split, "unseen")
    assert len(test_unseen) == unseen
    assert Counter(r.obj_id for r in test_unseen) == {i: LM_FRAMES[i] for i in lm.unseen(split)}
    training = lm_train_set(lm_root, split)
    assert len(training) == train
    assert not set(training) & set(held)
    assert set(training) | set(held) | set(test_unseen) == lm_all
    if split == "split3":
        assert set(lm_test_set(lm_root, split, "all")) == set(held) | set(test_unseen)


@pytest.mark.parametrize("split", SPLITS)
def test_occlusion_linemod_sets_reproduce_table1(lmo_root, split):
    _, _, seen, _, unseen = TABLE1[split]
    lmo = load_dataset_def("lmo")
    seen_set = lmo_test_set(lmo_root, split, "seen")
    unseen_set = lmo_test_set(lmo_root, split, "unseen")
    assert (len(seen_set), len(unseen_set)) == (seen, unseen)
    assert {r.obj_id for r in unseen_set} == set(lmo.unseen(split))
    # O-LM is test only: every instance is in exactly one of the two test sets, none trains
    assert set(seen_set) | set(unseen_set) == set(gt_records(lmo_root / "test"))
    assert not set(seen_set) & set(unseen_set)
    assert lmo["test_only"]


def test_holdout_is_deterministic_and_per_object(lm_root):
    records = gt_records(lm_root / "test", [6, 8])
    held, rest = split_holdout(records, [6, 8], 109, 2022)
    again, _ = split_holdout(list(reversed(records)), [6, 8], 109, 2022)
    assert held == again == by_object(held)
    alone, _ = split_holdout(gt_records(lm_root / "test", [6]), [6], 109, 2022)
    assert alone == [r for r in held if r.obj_id == 6]  # other objects do not change the draw
    other, _ = split_holdout(records, [6, 8], 109, 7)
    assert other != held
    assert len(rest) == LM_FRAMES[6] + LM_FRAMES[8] - 2 * 109
    ids = [r.im_id for r in held if r.obj_id == 6]
    assert len(set(ids)) == 109 and max(ids) > 1000  # spread over the whole sequence
    # restricting the objects keeps the holdout of the kept ones
    assert lm_test_set(lm_root, "split1", "seen", obj_ids=[6]) == alone
    with pytest.raises(ValueError, match="object 6 has 3 frames, fewer than the 109"):
        split_holdout(records[:3], [6])


def test_records_are_sorted_by_object_then_frame(lmo_root):
    records = lmo_test_set(lmo_root, "split2", "all")
    keys = [(r.obj_id, r.scene_id, r.im_id, r.inst_id) for r in records]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)
    first = records[0]
    assert isinstance(first, QueryRecord) and first.obj_id == 1 and first.inst_id == 0


def test_lmo_target_list_restricts_frames(lmo_root, tmp_path):
    targets = [{"scene_id": 2, "im_id": i, "obj_id": o, "inst_count": 1}
               for i in (3, 8) for o in (5, 6)]
    path = tmp_path / "test_targets_bop19.json"
    path.write_text(json.dumps(targets))
    records = lmo_test_set(lmo_root, "split1", "all", targets_path=path)
    assert {(r.im_id, r.obj_id) for r in records} == {(3, 5), (8, 5), (3, 6), (8, 6)}


@pytest.fixture
def tless_from_bop19_gt(shared_dir, tmp_path):
    """A T-LESS folder built from the official BOP'19 test GT (6,721 instances, no images)."""
    rows = list(csv.DictReader(open(shared_dir / "data/bop_mini/tless"
                                    / "tless_bop19_test_gt_as_results.csv")))
    gt = defaultdict(lambda: defaultdict(list))
    for row in rows:
        R = [float(v) for v in row["R"].split()]
        t = [float(v) for v in row["t"].split()]
        gt[int(row["scene_id"])][int(row["im_id"])].append(gt_entry(int(row["obj_id"]), R, t))
    for scene_id, frames in gt.items():
        write_scene(tmp_path / "tless" / "test_primesense", scene_id, frames)
    counts = Counter((int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"])) for r in rows)
    targets = [{"scene_id": s, "im_id": i, "obj_id": o, "inst_count": n}
               for (s, i, o), n in sorted(counts.items())]
    (tmp_path / "tless" / "test_targets_bop19.json").write_text(json.dumps(targets))
    return tmp_path / "tless", len(rows)


def test_tless_bop19_test_list(tless_from_bop19_gt):
    root, num_instances = tless_from_bop19_gt
    everything = tless_test_set(root, "all")
    assert len(everything) == num_instances == 6721
    assert len({(r.scene_id, r.im_id) for r in everything}) == 1000  # BOP'19: 1,000 images
    seen, unseen = tless_test_set(root, "seen"), tless_test_set(root, "unseen")
    assert {r.obj_id for r in seen} <= set(range(1, 19))
    assert {r.obj_id for r in unseen} == set(range(19, 31))
    assert sorted(seen + unseen, key=lambda r: r) == sorted(everything, key=lambda r: r)
    assert protocol_records("tless", root, "default", "unseen", obj_ids=[19]) == \
        [r for r in unseen if r.obj_id == 19]


def test_tless_visibility_filter_and_missing_target(tmp_path):
    root = tmp_path / "tless"
    info = {0: [{"visib_fract": 0.05}, {"visib_fract": 0.5}]}
    write_scene(root / "test_primesense", 1, {0: [gt_entry(20), gt_entry(20)]}, gt_info=info)
    targets = [{"scene_id": 1, "im_id": 0, "obj_id": 20, "inst_count": 2}]
    (root / "test_targets_bop19.json").write_text(json.dumps(targets))
    assert [r.inst_id for r in tless_test_set(root, "unseen")] == [0, 1]
    assert [r.inst_id for r in tless_test_set(root, "unseen", min_visib_fract=0.1)] == [1]
    targets.append({"scene_id": 1, "im_id": 0, "obj_id": 21, "inst_count": 1})
    (root / "test_targets_bop19.json").write_text(json.dumps(targets))
    with pytest.raises(BopFormatError, match="target object 21 is not in the ground truth"):
        tless_test_set(root, "unseen")


def test_bad_requests_are_reported(lm_root, tmp_path):
    with pytest.raises(ValueError, match="test set 'train' is not one of"):
        lm_test_set(lm_root, "split1", "train")
    with pytest.raises(KeyError, match="no split 'split4'"):
        lm_test_set(lm_root, "split4", "unseen")
    with pytest.raises(ValueError, match="unknown dataset 'ycbv'"):
        protocol_records("ycbv", lm_root, "split1", "seen")
    with pytest.raises(BopFormatError, match="split folder not found"):
        lm_test_set(tmp_path, "split1", "unseen")
    (tmp_path / "test" / "000003").mkdir(parents=True)
    with pytest.raises(BopFormatError, match="scene 3 has no ground truth"):
        lm_test_set(tmp_path, "split1", "unseen")
