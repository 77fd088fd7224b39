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
    with pytest.raises(tb.BankError, match="merge: output .* is an input of source"):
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


def planned(tmp_path, name, index, num_shards, shard_index, samples=4):
    """A shard as the renderer writes it: config["shard"] is the plan, the rest its settings."""
    rows = bankgen.subset(bankgen.template_rows(), index)
    objs = [o for o in bankgen.objects() if o.obj_id in set(rows["obj_id"].tolist())]
    config = {"render": {"samples": samples, "size_px": 32},
              "shard": {"num_shards": num_shards, "shard_index": shard_index}}
    return tb.save_bank(tmp_path / name, "templates", objs, rows, config=config, producer="t")


def assert_nothing_written(out):
    assert not out.exists() and not out.with_name(out.name + ".partial").exists()
    assert not out.with_name(out.name + ".lock").exists()


def test_merge_refuses_an_incomplete_shard_set(tmp_path, capsys):
    s0 = planned(tmp_path, "s0.h5", slice(0, 5), 2, 0)
    out = tmp_path / "m.h5"
    with pytest.raises(tb.BankError, match=r"s0\.h5 \(shard 0\) are of 2 shards.*shard\(s\) "
                                           r"\[1\] are missing.*--allow-partial"):
        tb.merge_banks(out, [s0])
    assert_nothing_written(out)
    tb.merge_banks(out, [s0], allow_partial=True)
    assert "warning: merge --allow-partial: incomplete shard set" in capsys.readouterr().err
    with tb.load_bank(out) as bank:
        assert len(bank) == 5 and "missing" in bank.config["incomplete_shard_set"][0]
    s1 = planned(tmp_path, "s1.h5", slice(5, 10), 2, 1)
    whole = tb.merge_banks(tmp_path / "whole.h5", [s1, s0])
    assert len(tb.load_bank(whole)) == 10 and "incomplete_shard_set" not in tb.load_bank(
        whole).config


def test_merge_refuses_shards_of_different_settings(tmp_path):
    s0 = planned(tmp_path, "s0.h5", slice(0, 5), 2, 0, samples=4)
    s1 = planned(tmp_path, "s1.h5", slice(5, 10), 2, 1, samples=16)
    out = tmp_path / "m.h5"
    with pytest.raises(tb.BankError, match=r"s1\.h5 differs in \['render\.samples'\] from "
                                           r".*s0\.h5") as err:
        tb.merge_banks(out, [s0, s1])
    assert "incomplete shard set" in str(err.value)  # each render is missing a shard, too
    assert_nothing_written(out)
    four = planned(tmp_path, "q1.h5", slice(5, 10), 4, 1)
    with pytest.raises(tb.BankError, match=r"q1\.h5 is shard 1 of 4, .*s0\.h5 of 2"):
        tb.merge_banks(out, [s0, four])
    twice = planned(tmp_path, "again.h5", slice(5, 10), 2, 0)
    with pytest.raises(tb.BankError, match=r"shard\(s\) \[0\] of 2 given twice"):
        tb.merge_banks(out, [s0, twice])
    assert_nothing_written(out)


def test_merge_cli_shard_set_and_allow_partial(tmp_path):
    s0 = planned(tmp_path, "s0.h5", slice(0, 5), 2, 0)
    out = tmp_path / "m.h5"

    def merge(*extra):
        return subprocess.run([sys.executable, "-m", "template_bank", "merge", str(out), str(s0),
                               *extra], capture_output=True, text=True)

    refused = merge()
    assert refused.returncode == 1 and str(s0) in refused.stderr and "missing" in refused.stderr
    assert "Traceback" not in refused.stderr
    assert_nothing_written(out)
    allowed = merge("--allow-partial")
    assert allowed.returncode == 0 and "warning" in allowed.stderr, allowed.stderr
    assert tb.validate_bank(out) == []


def test_merge_interrupted_exits_130_and_leaves_nothing(tmp_path):
    import os
    import signal
    import time

    rows = bankgen.template_rows(obj_ids=(1, 2), views_per_obj=16, inplane_steps=36, size=32)
    n = len(rows["obj_id"])  # 1152 rows: a merge that takes long enough to be caught
    parts = [tb.save_bank(tmp_path / f"s{i}.h5", "templates", bankgen.objects(),
                          bankgen.subset(rows, part), config={}, producer="t")
             for i, part in enumerate([slice(0, n // 2), slice(n // 2, n)])]
    out = tmp_path / "m.h5"
    lock = tmp_path / "m.h5.lock"
    proc = subprocess.Popen([sys.executable, "-m", "template_bank", "merge", str(out),
                             *map(str, parts)], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not lock.exists():
        assert proc.poll() is None and time.monotonic() < deadline, "merge ended too soon"
        time.sleep(0.002)
    os.kill(proc.pid, signal.SIGSTOP)  # hold it mid-merge, then interrupt it there
    os.kill(proc.pid, signal.SIGINT)
    os.kill(proc.pid, signal.SIGCONT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in err, err
    assert_nothing_written(out)
