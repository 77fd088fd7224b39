"""Writer / reader round trips, the objects table, fork safety, resume, append and atomicity."""

import multiprocessing as mp
import pickle
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import bankgen
import h5py
import numpy as np
import pytest

import template_bank as tb
from template_bank.writer import partial_path

ROOT = Path(__file__).resolve().parents[1]


def write(path, rows=None, kind="templates", objects=None, **kw):
    rows = bankgen.template_rows() if rows is None else rows
    return tb.save_bank(path, kind, objects or bankgen.objects(), rows, config={"test": 1},
                        producer="tests", **kw)


def test_round_trip_templates(tmp_path):
    rows = bankgen.template_rows(obj_ids=(3, 1), views_per_obj=4, size=24)
    path = write(tmp_path / "b.h5", rows, objects=bankgen.objects((3, 1)))
    with tb.load_bank(path) as bank:
        assert bank.kind == "templates" and len(bank) == 8 and bank.image_size == (24, 24)
        assert bank.object_ids == [3, 1]  # row order, not sorted
        assert bank.rows_of(1) == slice(4, 8)
        for name in ("rgb", "mask", "R_m2c", "t_m2c", "K", "obj_id", "view_id", "view_dir"):
            np.testing.assert_array_equal(bank.read(name), rows[name])
        np.testing.assert_allclose(bank.read("depth_mm"), rows["depth_mm"], atol=0.05)
        assert bank.read("rgb").dtype == np.uint8 and bank.read("depth").dtype == np.uint16
        assert bank.object(3).symmetry == {} and bank.object(2 - 1).name == "obj1"
        assert bank.config == {"test": 1} and bank.versions["template_bank"] == tb.__version__
        row = bank[5]
        assert row["obj_id"] == 1 and row["rgb"].shape == (24, 24, 3)


def test_images_compressed_and_per_row_fields_plain(tmp_path):
    """Per-row fields share chunks across batches: they are stored uncompressed, so a batch
    writes only its own rows' bytes and a SIGKILL mid-write cannot make committed rows in the
    same chunk unreadable (a compressed chunk is rewritten whole; CI saw that resume fail)."""
    path = write(tmp_path / "b.h5")
    with h5py.File(path) as f:
        group = f["templates"]
        for name, ds in group.items():
            image = ds.chunks[0] == 1 and ds.ndim >= 3
            assert (ds.compression == "gzip") == image, name
            assert image or ds.chunks[0] > 1, name


def test_fancy_index_any_order(tmp_path):
    rows = bankgen.template_rows()
    with tb.load_bank(write(tmp_path / "b.h5", rows)) as bank:
        index = np.array([7, 2, 2, 9, 0])
        np.testing.assert_array_equal(bank.read("rgb", index), rows["rgb"][index])
        with pytest.raises(IndexError):
            bank.read("rgb", [0, 99])
        with pytest.raises(tb.BankError, match="no field 'nope'"):
            bank.read("nope")
        with pytest.raises(tb.BankError, match="no object 42"):
            bank.rows_of(42)


def test_round_trip_queries_with_optional_depth(tmp_path):
    rows = bankgen.query_rows()
    rows["depth_mm"] = rows["mask"] * 400.0
    path = write(tmp_path / "q.h5", rows, kind="queries", optional_fields=("depth",))
    with tb.load_bank(path) as bank:
        assert bank.kind == "queries" and "depth" in bank.fields
        np.testing.assert_array_equal(bank.read("mask_visib"), rows["mask_visib"])
        np.testing.assert_allclose(bank.read("visib_fract"), 0.5, atol=0.05)
    assert tb.validate_bank(path) == []


def _child_read(bank, index, queue):
    queue.put(bank.read("rgb", index).sum())


def test_fork_and_pickle_safe(tmp_path):
    rows = bankgen.template_rows()
    bank = tb.load_bank(write(tmp_path / "b.h5", rows))
    bank.read("rgb", 0)  # the parent holds an open handle before forking
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_child_read, args=(bank, i, queue)) for i in (1, 4, 8)]
    for p in procs:
        p.start()
    sums = sorted(queue.get(timeout=30) for _ in procs)
    for p in procs:
        p.join(timeout=30)
        assert p.exitcode == 0
    assert sums == sorted(int(rows["rgb"][i].sum()) for i in (1, 4, 8))
    assert bank.read("rgb", 2).sum() == rows["rgb"][2].sum()  # parent handle still good
    clone = pickle.loads(pickle.dumps(bank))
    np.testing.assert_array_equal(clone.read("mask"), rows["mask"])


def test_writer_rejects_bad_batches(tmp_path):
    rows = bankgen.template_rows()
    w = tb.BankWriter(tmp_path / "b.h5", "templates", (32, 32), config={}, producer="t")
    with pytest.raises(tb.BankError, match="undeclared objects"):
        w.append(rows)
    for obj in bankgen.objects():
        w.add_object(obj)
    bad = dict(rows, rgb=rows["rgb"].astype(np.float32))
    with pytest.raises(tb.BankError, match="rgb must be uint8"):
        w.append(bad)
    with pytest.raises(tb.BankError, match=r"mask has shape \(10, 31, 32\)"):
        w.append(dict(rows, mask=rows["mask"][:, 1:]))
    t = rows["t_m2c"].copy()
    t[3, 0] = np.nan
    with pytest.raises(tb.BankError, match=r"t_m2c contains NaN.*\[3\]"):
        w.append(dict(rows, t_m2c=t))
    with pytest.raises(tb.BankError, match=r"missing \['level'\], unexpected \['lvl'\]"):
        w.append({("lvl" if k == "level" else k): v for k, v in rows.items()})
    with pytest.raises(tb.BankError, match="depth_mm outside"):
        w.append(dict(rows, depth_mm=rows["depth_mm"] * 1e3))
    w.append(bankgen.subset(rows, slice(0, 5)))  # object 1
    w.append(bankgen.subset(rows, slice(5, 7)))  # object 2
    with pytest.raises(tb.BankError, match="rows of object 1 must be contiguous"):
        w.append(bankgen.subset(rows, slice(0, 1)))
    w.append(bankgen.subset(rows, slice(7, 10)))
    path = w.close()
    assert tb.validate_bank(path) == [] and len(tb.load_bank(path)) == 10


def test_writer_refuses_paths(tmp_path):
    write(tmp_path / "b.h5")
    with pytest.raises(tb.BankError, match="exists"):
        write(tmp_path / "b.h5")
    with pytest.raises(tb.BankError, match="does not exist"):
        write(tmp_path / "nope" / "b.h5")
    with pytest.raises(ValueError, match="unknown bank kind"):
        tb.BankWriter(tmp_path / "c.h5", "meshes", (8, 8), config={}, producer="t")
    with pytest.raises(ValueError, match="optional field 'view_id' is not part of a queries"):
        tb.BankWriter(tmp_path / "c.h5", "queries", (8, 8), config={}, producer="t",
                      optional_fields=("view_id",))


def test_failed_validation_leaves_no_bank(tmp_path):
    rows = bankgen.template_rows()
    rows["t_m2c"] = rows["t_m2c"] / 1000.0  # metres where mm are declared
    with pytest.raises(tb.ValidationError, match="metres"):
        write(tmp_path / "b.h5", rows)
    assert not (tmp_path / "b.h5").exists()
    with pytest.raises(tb.IncompleteBankError):
        tb.load_bank(partial_path(tmp_path / "b.h5"))


def test_resume_continues_and_skips_done_rows(tmp_path):
    rows = bankgen.template_rows()
    out = tmp_path / "b.h5"
    w = tb.BankWriter(out, "templates", (32, 32), config={"a": 1}, producer="t")
    for obj in bankgen.objects():
        w.add_object(obj)
    w.append(bankgen.subset(rows, slice(0, 6)))
    w.abort()
    assert not out.exists() and partial_path(out).exists()
    with pytest.raises(tb.BankError, match=r"another configuration \(differs in \['a'\]\)"):
        tb.BankWriter(out, "templates", (32, 32), config={"a": 2}, producer="t", mode="resume")
    w = tb.BankWriter(out, "templates", (32, 32), config={"a": 1}, producer="t", mode="resume")
    done = w.existing("obj_id", "view_id")
    assert len(done["obj_id"]) == 6 and w.num_rows == 6
    w.add_object(bankgen.objects()[1])  # the same metadata again is fine
    with pytest.raises(tb.BankError, match="differs from the one already in the bank"):
        w.add_object(tb.ObjectInfo(2, "other", 5.0))
    w.append(bankgen.subset(rows, slice(6, 10)))
    w.close()
    with tb.load_bank(out) as bank:
        np.testing.assert_array_equal(bank.read("rgb"), rows["rgb"])


def test_append_to_finished_bank_keeps_original_until_done(tmp_path):
    rows = bankgen.template_rows(obj_ids=(1, 2, 3))
    out = write(tmp_path / "b.h5", bankgen.subset(rows, slice(0, 10)))
    w = tb.BankWriter(out, "templates", (32, 32), config={"test": 1}, producer="t",
                      mode="append")
    w.add_object(bankgen.objects((3,))[0])
    w.append(bankgen.subset(rows, slice(10, 15)))
    assert len(tb.load_bank(out)) == 10  # the original is untouched while appending
    w.close()
    with tb.load_bank(out) as bank:
        assert len(bank) == 15 and bank.rows_of(3) == slice(10, 15)
        np.testing.assert_array_equal(bank.read("view_dir"), rows["view_dir"])


CRASHER = textwrap.dedent("""
    import os, signal, sys
    sys.path[:0] = [{root!r}, {tests!r}]
    import bankgen, template_bank as tb
    rows = bankgen.template_rows()
    w = tb.BankWriter({out!r}, "templates", (32, 32), config={{}}, producer="t",
                      mode=sys.argv[1])
    for o in bankgen.objects():
        w.add_object(o)
    start = w.num_rows
    for i in range(start, 10):
        w.append(bankgen.subset(rows, slice(i, i + 1)))
        if sys.argv[1] == "create" and i == 6:
            os.kill(os.getpid(), signal.SIGKILL)  # die mid-render, as an OOM kill would
    w.close()
""")


def test_killed_writer_never_reads_complete_and_resumes(tmp_path):
    out = tmp_path / "b.h5"
    script = tmp_path / "crash.py"
    script.write_text(CRASHER.format(root=str(ROOT), tests=str(ROOT / "tests"), out=str(out)))
    first = subprocess.run([sys.executable, str(script), "create"], capture_output=True)
    assert first.returncode == -signal.SIGKILL
    assert not out.exists()
    problems = tb.validate_bank(partial_path(out))
    assert any("'complete' is false" in p for p in problems)
    second = subprocess.run([sys.executable, str(script), "resume"], capture_output=True,
                            text=True)
    assert second.returncode == 0, second.stderr
    with tb.load_bank(out) as bank:
        np.testing.assert_array_equal(bank.read("rgb"), bankgen.template_rows()["rgb"])
        keys = list(zip(bank.read("obj_id"), bank.read("view_id"), strict=True))
        assert len(set(keys)) == len(keys) == 10


def test_uncommitted_rows_are_dropped_on_resume(tmp_path):
    rows = bankgen.template_rows()
    out = tmp_path / "b.h5"
    w = tb.BankWriter(out, "templates", (32, 32), config={}, producer="t")
    for obj in bankgen.objects():
        w.add_object(obj)
    w.append(bankgen.subset(rows, slice(0, 4)))
    w.abort()
    with h5py.File(partial_path(out), "r+") as h5:  # a batch written but never committed
        for name in h5["templates"]:
            h5["templates"][name].resize(6, axis=0)
    w = tb.BankWriter(out, "templates", (32, 32), config={}, producer="t", mode="resume")
    assert w.num_rows == 4
    w.append(bankgen.subset(rows, slice(4, 10)))
    w.close()
    assert tb.validate_bank(out) == []


def test_features_round_trip_and_staleness(tmp_path):
    path = write(tmp_path / "b.h5")
    maps = np.random.default_rng(0).normal(size=(10, 16, 5, 5)).astype(np.float32)
    masks = (maps[:, 0] > 0).astype(np.uint8)
    tb.save_features(path, maps, masks, extractor="base", checkpoint_sha256="ab" * 32,
                     mask_rule="resize>0")
    got_maps, got_masks = tb.load_features(path, "ab" * 32)
    assert got_maps.dtype == np.float16
    np.testing.assert_allclose(got_maps, maps, atol=2e-3, rtol=1e-3)
    np.testing.assert_array_equal(got_masks, masks)
    with h5py.File(path) as f:  # maps one chunk per row (compressed), masks shared (plain)
        assert f["features/maps"].compression == "gzip" and f["features/maps"].chunks[0] == 1
        assert f["features/masks"].compression is None
    with pytest.raises(tb.BankError, match="computed by checkpoint abababababab"):
        tb.load_features(path, "cd" * 32)
    assert tb.validate_bank(path) == []
    w = tb.FeatureWriter(path, extractor="base", checkpoint_sha256="cd" * 32, channels=16,
                         grid=(5, 5), mask_rule="resize>0")
    w.write(0, maps[:4], masks[:4])
    with pytest.raises(tb.BankError, match="expected row 4, got 6"):
        w.write(6, maps[6:], masks[6:])
    with pytest.raises(tb.BankError, match="4 of 10 rows"):
        w.close()
    with pytest.raises(tb.BankError, match="incomplete"):
        tb.load_features(path, "cd" * 32)
