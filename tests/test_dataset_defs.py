"""The declarative dataset definitions against the paper's Table 1 and the shared models."""

import json

import numpy as np
import pytest

from posekit.datasets import load_dataset_def
from template_bank import ObjectInfo


def test_linemod_objects_and_splits_match_the_paper():
    lm = load_dataset_def("lm")
    assert len(lm.object_ids) == 13 and 3 not in lm.object_ids and 7 not in lm.object_ids
    names = {i: lm.objects[i]["name"] for i in lm.object_ids}
    assert [names[i] for i in lm.unseen("split1")] == ["ape", "benchvise", "cam", "can"]
    assert [names[i] for i in lm.unseen("split2")] == ["cat", "driller", "duck", "eggbox"]
    assert [names[i] for i in lm.unseen("split3")] == ["glue", "holepuncher", "iron", "lamp",
                                                       "phone"]
    unseen = sum((lm.unseen(s) for s in lm.splits), [])
    assert sorted(unseen) == lm.object_ids  # the three splits partition the 13 objects
    per = lm["seen_holdout"]["frames_per_object"]
    assert [len(lm.seen(s)) * per for s in ("split1", "split2", "split3")] == [981, 981, 872]


def test_symmetric_objects_are_eggbox_and_glue_only():
    lm = load_dataset_def("lm")
    symmetric = [lm.objects[i]["name"] for i in lm.object_ids
                 if ObjectInfo(**lm.object_fields(i)).is_symmetric]
    assert symmetric == ["eggbox", "glue"]
    axis = lm.object_fields(10)["symmetry"]["symmetries_continuous"][0]["axis"]
    assert axis == [0, 0, 1]


def test_occlusion_linemod_inherits_and_splits():
    lm, lmo = load_dataset_def("lm"), load_dataset_def("lmo")
    assert lmo.object_ids == [1, 5, 6, 8, 9, 10, 11, 12] and lmo["test_only"]
    for split in ("split1", "split2", "split3"):
        assert lmo.unseen(split) == sorted(set(lm.unseen(split)) & set(lmo.object_ids))
    np.testing.assert_allclose(lmo["camera"]["K"], lm["camera"]["K"])


def test_tless_seen_unseen():
    tless = load_dataset_def("tless")
    assert tless.object_ids == list(range(1, 31))
    assert tless.seen("default") == list(range(1, 19))
    assert tless.unseen("default") == list(range(19, 31))


def test_diameters_agree_with_shared_models(shared_dir):
    info = json.loads((shared_dir / "data/bop_mini/lm/models/models_info.json").read_text())
    lm = load_dataset_def("lm")
    for key, value in info.items():
        assert lm.objects[int(key)]["diameter_mm"] == pytest.approx(value["diameter"], abs=1e-3)


def test_bad_names_are_reported(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="no dataset definition 'ycbv'.*known: .*'lm'"):
        load_dataset_def("ycbv")
    with pytest.raises(KeyError, match="no split 'split9'"):
        load_dataset_def("lm").unseen("split9")
    (tmp_path / "bad.json").write_text(json.dumps({"name": "bad", "objects": [{"obj_id": 1}],
                                                   "splits": {"s": {"unseen": [2]}}}))
    monkeypatch.setenv("TEMPLATE_POSE_DATASETS", str(tmp_path))
    with pytest.raises(ValueError, match=r"bad.json: split 's' names unknown objects \[2\]"):
        load_dataset_def("bad")
