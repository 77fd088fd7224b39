"""Merging shards: physical copy, provenance, refusal of duplicates and mismatches."""

import subprocess
import sys

import bankgen
import h5py
import numpy as np
import pytest

import template_bank as tb
from template_bank.h5util import read_json, sha256_file


def shard(tmp_path, name, index, obj_ids=(1, 2), **kw):
    rows = bankgen.subset(bankgen.template_rows(obj_ids=obj_ids, **kw), index)
    objs = [o for o in bankgen.objects(obj_ids) if o.obj_id in set(rows["obj_id"].tolist())]
    return tb.save_bank(tmp_path / name, "templates", objs, rows, config={"shard": name},
                        producer="tests")


def test_contiguous_shards_merge_in_order(tmp_path):
    full = bankgen.template_rows()
    parts = [shard(tmp_path, f"s{i}.h5", sl) for i, sl in
             enumerate([slice(0, 3), slice(3, 7), slice(7, 10)])]  # object 1 spans s0 and s1
    out = tb.merge_banks(tmp_path / "merged.h5", parts)
    assert tb.validate_bank(out) == []
    with tb.load_bank(out) as bank:
        np.testing.assert_array_equal(bank.read("rgb"), full["rgb"])
        np.testing.assert_allclose(bank.read("depth_mm"), full["depth_mm"], atol=0.05)
        assert bank.rows_of(1) == slice(0, 5) and bank.rows_of(2) == slice(5, 10)
        assert bank.config == {"merged_from": [{"shard": "s0.h5"}, {"shard": "s1.h5"},
                                               {"shard": "s2.h5"}]}
    with h5py.File(out) as h5:
        sources = read_json(h5["meta"], "merge_sources")
        assert not any(h5[f"templates/{n}"].is_virtual for n in h5["templates"])
    assert [s["dest_ranges"] for s in sources] == [[[0, 3]], [[3, 7]], [[7, 10]]]
    assert sources[1]["sha256"] == sha256_file(parts[1]) and sources[1]["rows"] == 4


def test_interleaved_shards_are_regrouped_by_object(tmp_path):
    a = shard(tmp_path, "a.h5", [0, 1, 5, 6])  # objects 1 and 2
    b = shard(tmp_path, "b.h5", [2, 3, 4, 7, 8, 9])
    out = tb.merge_banks(tmp_path / "m.h5", [a, b])
    with tb.load_bank(out) as bank:
        assert bank.read("obj_id").tolist() == [1] * 5 + [2] * 5
        assert sorted(bank.read("view_id", bank.rows_of(1)).tolist()) == sorted(
            bankgen.template_rows()["view_id"][:5].tolist())
    with h5py.File(out) as h5:
        ranges = [s["dest_ranges"] for s in read_json(h5["meta"], "merge_sources")]
    assert ranges == [[[0, 2], [5, 7]], [[2, 5], [7, 10]]]


def test_merge_refuses_overlap_duplicates_and_mismatch(tmp_path):
    a = shard(tmp_path, "a.h5", slice(0, 6))
    b = shard(tmp_path, "b.h5", slice(5, 10))
    with pytest.raises(tb.BankError, match=r"duplicate row .*row 5 of .*a.h5 and row 0 of .*b.h5"):
        tb.merge_banks(tmp_path / "m.h5", [a, b])
    assert not (tmp_path / "m.h5").exists() and not (tmp_path / "m.h5.partial").exists()
    with pytest.raises(tb.BankError, match="is the same file as"):
        tb.merge_banks(tmp_path / "m.h5", [a, a])
    small = shard(tmp_path, "small.h5", slice(6, 10), size=16)
    with pytest.raises(tb.BankError, match=r"image_size \(16, 16\)"):
        tb.merge_banks(tmp_path / "m.h5", [a, small])
    other = tb.save_bank(tmp_path / "o.h5", "templates", [tb.ObjectInfo(2, "not2", 50.0)],
                         bankgen.subset(bankgen.template_rows(), slice(6, 10)), config={},
                         producer="t")
    with pytest.raises(tb.BankError, match="object 2 differs between"):
        tb.merge_banks(tmp_path / "m.h5", [a, other])
    with pytest.raises(tb.BankError, match="also one of the sources"):
        tb.merge_banks(a, [a, other])


def test_merge_cli(tmp_path):
    a = shard(tmp_path, "a.h5", slice(0, 5))
    b = shard(tmp_path, "b.h5", slice(5, 10))
    run = subprocess.run([sys.executable, "-m", "template_bank", "merge", str(tmp_path / "m.h5"),
                          str(a), str(b)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    info = subprocess.run([sys.executable, "-m", "template_bank", "info", "--json",
                           str(tmp_path / "m.h5")], capture_output=True, text=True)
    import json

    summary = json.loads(info.stdout)
    assert summary["num_rows"] == 10 and summary["kind"] == "templates"
    assert [(o["obj_id"], o["rows"]) for o in summary["objects"]] == [(1, 5), (2, 5)]
    assert summary["features"] is None and summary["image_size"] == [32, 32]
    again = subprocess.run([sys.executable, "-m", "template_bank", "merge",
                            str(tmp_path / "m.h5"), str(a), str(b)], capture_output=True,
                           text=True)
    assert again.returncode == 1 and "exists" in again.stderr
