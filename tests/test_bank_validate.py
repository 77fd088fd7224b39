"""The validator against a corpus of deliberately broken files, made here from valid ones."""

import subprocess
import sys

import bankgen
import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import template_bank as tb
from posekit.geometry.poses import random_rotations


@pytest.fixture
def bank(tmp_path):
    return tb.save_bank(tmp_path / "bank.h5", "templates", bankgen.objects(),
                        bankgen.template_rows(), config={}, producer="tests")


@pytest.fixture
def queries(tmp_path):
    return tb.save_bank(tmp_path / "q.h5", "queries", bankgen.objects(), bankgen.query_rows(),
                        config={}, producer="tests")


def mutate(path, fn):
    with h5py.File(path, "r+") as h5:
        fn(h5)
    return path


def set_row(name, row, value, group="templates"):
    def fn(h5):
        h5[group][name][row] = value
    return fn


def replace(name, transform, group="templates"):
    def fn(h5):
        ds = h5[group][name]
        data, attrs = transform(ds[()]), dict(ds.attrs)
        del h5[group][name]
        new = h5[group].create_dataset(name, data=data)
        new.attrs.update(attrs)
    return fn


def rotation_scaled(h5):
    h5["templates"]["R_m2c"][4] = h5["templates"]["R_m2c"][4] * 1.01


def reflection(h5):
    h5["templates"]["R_m2c"][2] = h5["templates"]["R_m2c"][2] * np.array([[1], [1], [-1]])


def metres(h5):
    h5["templates"]["t_m2c"][...] = h5["templates"]["t_m2c"][()] / 1000


def depth_scale_metres(h5):
    h5["templates"]["depth"].attrs["depth_scale_mm"] = 0.0001


def wrong_K(h5):
    K = h5["templates"]["K"][1]
    K[0, 0] = -K[0, 0]
    h5["templates"]["K"][1] = K


def depth_outside(h5):
    d = h5["templates"]["depth"][3]
    d[0, 0] = 4000
    h5["templates"]["depth"][3] = d


def origin_elsewhere(h5):
    K = h5["templates"]["K"][6]
    K[0, 2] = 0.0  # the principal point moves away from the disc
    h5["templates"]["K"][6] = K


def mask_two(h5):
    m = h5["templates"]["mask"][5]
    m[m == 1] = 2
    h5["templates"]["mask"][5] = m


def objects_ranges(h5):
    h5["objects"]["row_count"][0] = 4


def duplicate_ids(h5):
    h5["objects"]["obj_id"][1] = 1


def extra_dataset(h5):
    h5["templates"].create_dataset("surprise", data=np.zeros(10))


def blender_frame(h5):
    h5.attrs["camera_convention"] = "blender"


def zero_axis(h5):
    h5["objects"]["symmetry"][1] = '{"symmetries_continuous": [{"axis": [0, 0, 0]}]}'


def same_key(names, group="templates"):
    """Row 1 takes row 0's key: the same view (or instance) twice."""
    def fn(h5):
        for name in names:
            h5[group][name][1] = h5[group][name][0]
    return fn


CORPUS = [
    ("complete false", lambda h5: h5.attrs.__setitem__("complete", False), "'complete' is false"),
    ("complete missing", lambda h5: h5.attrs.__delitem__("complete"), "'complete' is missing"),
    ("major 2", lambda h5: h5.attrs.__setitem__("schema_version", "2.0.0"), "major 2"),
    ("bad version", lambda h5: h5.attrs.__setitem__("schema_version", "one"), "not a semantic"),
    ("not a bank", lambda h5: h5.attrs.__setitem__("format", "blenderproc"), "not a template bank"),
    ("rgb dtype", replace("rgb", lambda a: a.astype(np.float32)), "/templates/rgb: dtype float32"),
    ("mask shape", replace("mask", lambda a: a[:, :16]), "/templates/mask: shape (10, 16, 32)"),
    ("row count", replace("obj_id", lambda a: a[:9]), "/templates/obj_id: shape (9,)"),
    ("missing field", lambda h5: h5["templates"].__delitem__("K"), "/templates/K is missing"),
    ("not orthonormal", rotation_scaled, "/templates/R_m2c[4]: not a rotation"),
    ("reflection", reflection, "R_m2c[2]: not a rotation (max |R R^T - I| = "),
    ("reflection det", reflection, "det = -1.0000"),
    ("metres", metres, "t_m2c[0]: camera at 0.4 from the object origin"),
    ("depth units", depth_scale_metres, "/templates/depth[0]: median depth"),
    ("nan", set_row("t_m2c", 8, [np.nan, 0, 400]), "/templates/t_m2c[8] contains NaN"),
    ("K", wrong_K, "/templates/K[1]: not a pinhole"),
    ("depth outside mask", depth_outside, "/templates/depth[3]: non-zero depth outside the mask"),
    ("view_dir", set_row("view_dir", 7, [0, 0, 1.0]), "/templates/view_dir[7]: differs"),
    ("origin outside", origin_elsewhere, "/templates/mask[6]: the object origin projects"),
    ("view id", set_row("view_id", 3, 0), "/templates/view_dir[3]: not the direction of view_id 0"),
    ("level", set_row("level", 2, 9), "/templates/level[2]: must be -1"),
    ("mask values", mask_two, "/templates/mask[5]: values other than 0 and 1"),
    ("inplane", set_row("inplane_deg", 9, 360.0), "/templates/inplane_deg[9]: outside [0, 360)"),
    ("object ranges", objects_ranges, "/objects row 1 (obj 2): rows [5, 10) do not continue"),
    ("object ids", duplicate_ids, "/objects/obj_id has duplicates"),
    ("diameter", set_row("diameter_mm", 0, 0.1, group="objects"), "diameter_mm[0] (obj 1)"),
    ("extra dataset", extra_dataset, "/templates/surprise: not part of schema 1.1.0"),
    ("convention", blender_frame, "'camera_convention' is 'blender', the contract says 'opencv'"),
    ("config", lambda h5: h5["meta"].__delitem__("config"), "/meta/config is missing"),
    ("zero symmetry axis", zero_axis,
     "/objects/symmetry[1] (obj 2): symmetries_continuous[0]: axis [0, 0, 0] is not"),
    ("duplicate row key", same_key(["view_id", "view_dir", "R_m2c", "t_m2c", "rgb", "mask"]),
     "/templates rows 0 and 1 have the same row key (obj_id=1, level=1, view_id="),
    ("empty", lambda h5: [h5["templates"][n].resize(0, axis=0) for n in h5["templates"]]
     + [h5["templates"].attrs.__setitem__("rows_committed", 0)], "/templates has no rows"),
]


@pytest.mark.parametrize("name,fn,message", CORPUS, ids=[c[0] for c in CORPUS])
def test_broken_corpus_rejected_with_message(bank, name, fn, message):
    assert tb.validate_bank(bank) == []
    mutate(bank, fn)
    problems = tb.validate_bank(bank)
    assert problems, f"{name}: accepted"
    assert any(message in p and str(bank) in p for p in problems), problems


def test_newer_minor_accepted_with_extra_content(bank):
    mutate(bank, lambda h5: h5.attrs.__setitem__("schema_version", "1.7.2"))
    mutate(bank, extra_dataset)
    assert tb.validate_bank(bank) == []
    assert len(tb.load_bank(bank)) == 10


def test_unknown_major_refused_by_reader(bank):
    mutate(bank, lambda h5: h5.attrs.__setitem__("schema_version", "2.1.0"))
    with pytest.raises(tb.SchemaVersionError, match="major 2.*reads major 1"):
        tb.load_bank(bank)


def test_missing_truncated_and_foreign_files(tmp_path, bank):
    assert "no such file" in tb.validate_bank(tmp_path / "absent.h5")[0]
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(bank.read_bytes()[: bank.stat().st_size // 2])
    assert "truncated" in tb.validate_bank(truncated)[0]
    text = tmp_path / "notes.h5"
    text.write_text("hello")
    assert "not an HDF5 file" in tb.validate_bank(text)[0]
    with h5py.File(tmp_path / "other.h5", "w") as h5:
        h5["x"] = 1
    assert "not a template bank" in tb.validate_bank(tmp_path / "other.h5")[0]
    for path in (truncated, text, tmp_path / "other.h5"):
        with pytest.raises(tb.NotABankError, match=str(path.name)):
            tb.load_bank(path)


QUERY_CORPUS = [
    ("visible outside", replace("mask_visib", lambda a: np.ones_like(a), group="queries"),
     "/queries/mask_visib[0]: visible pixels outside the full mask"),
    ("fraction", set_row("visib_fract", 2, 0.9, group="queries"),
     "/queries/visib_fract[2]: 0.900 but mask_visib / mask = 0.5"),
    ("fraction range", set_row("visib_fract", 1, 1.5, group="queries"),
     "/queries/visib_fract[1]: outside [0, 1]"),
    ("duplicate instance", same_key(["scene_id", "im_id", "inst_id"], group="queries"),
     "/queries rows 0 and 1 have the same row key (obj_id=1, scene_id="),
    ("float rgb", replace("rgb", lambda a: a.astype(np.float32) / 255, group="queries"),
     "/queries/rgb: dtype float32, the contract says uint8"),
]


@pytest.mark.parametrize("name,fn,message", QUERY_CORPUS, ids=[c[0] for c in QUERY_CORPUS])
def test_broken_query_sets(queries, name, fn, message):
    assert tb.validate_bank(queries) == []
    mutate(queries, fn)
    assert any(message in p for p in tb.validate_bank(queries)), tb.validate_bank(queries)


def test_bad_features_group(bank):
    maps = np.zeros((10, 4, 3, 3), np.float32)
    tb.save_features(bank, maps, np.ones((10, 3, 3), np.uint8), extractor="x",
                     checkpoint_sha256="0" * 64, mask_rule="r")
    assert tb.validate_bank(bank) == []
    mutate(bank, lambda h5: h5["features"].__delitem__("masks"))
    assert any("'maps' and 'masks' are required" in p for p in tb.validate_bank(bank))


def test_cli_exit_codes_and_messages(bank, tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, "-m", "template_bank", *map(str, args)],
                              capture_output=True, text=True)

    ok = run("validate", bank)
    assert ok.returncode == 0 and ok.stdout.startswith("OK")
    mutate(bank, rotation_scaled)
    bad = run("validate", bank)
    assert bad.returncode == 1 and "/templates/R_m2c[4]: not a rotation" in bad.stderr
    assert run("validate").returncode == 2
    assert run("info", tmp_path / "absent.h5").returncode == 1


@pytest.mark.parametrize("limit", ["0", "-1"])
def test_max_problems_below_one_is_refused_not_ok(bank, limit):
    mutate(bank, set_row("t_m2c", 8, [np.nan, 0, 400]))
    before = bank.read_bytes()
    run = subprocess.run([sys.executable, "-m", "template_bank", "validate", "--max-problems",
                          limit, str(bank)], capture_output=True, text=True)
    assert run.returncode == 2 and "OK" not in run.stdout, run.stdout
    assert f"--max-problems: must be at least 1, got {limit}" in run.stderr
    with pytest.raises(ValueError, match="max_problems must be at least 1"):
        tb.validate_bank(bank, max_problems=int(limit))
    assert bank.read_bytes() == before


@pytest.mark.parametrize("where,fn", [("/meta/config", lambda h5: h5["meta"]["config"].__setitem__(
    (), "{not json")), ("/objects", zero_axis)])
def test_info_on_a_damaged_table_is_one_line_naming_the_bank(bank, where, fn):
    mutate(bank, fn)
    before = bank.read_bytes()
    run = subprocess.run([sys.executable, "-m", "template_bank", "info", str(bank)],
                         capture_output=True, text=True)
    assert run.returncode == 1 and "Traceback" not in run.stderr, run.stderr
    assert run.stderr.count("\n") == 1 and f"{bank}: {where} is unreadable" in run.stderr
    with pytest.raises(tb.NotABankError, match=where):  # what eval and index then report
        tb.load_bank(bank)
    assert bank.read_bytes() == before


def test_cli_closed_stdout_exits_quietly(bank):
    """``python -m template_bank info bank.h5 | head -1``: no BrokenPipeError traceback."""
    proc = subprocess.Popen([sys.executable, "-m", "template_bank", "info", str(bank)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the first line is written
    err = proc.stderr.read().decode()
    assert proc.wait() == 141 and err == "", err


@settings(max_examples=20, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(1.001, 1.5))
def test_property_rotations(tmp_path_factory, seed, scale):
    """Any proper rotation with a consistent view_dir is accepted; any scaled one is refused."""
    rng = np.random.default_rng(seed)
    rows = bankgen.template_rows(obj_ids=(1,), views_per_obj=3)
    R = random_rotations(3, rng)
    t = rows["t_m2c"]
    # Keep the object where the mask is: rotate about the origin only (t stays on the axis).
    rows["R_m2c"] = R
    rows["view_dir"] = -np.einsum("nji,nj->ni", R, t) / np.linalg.norm(t, axis=1)[:, None]
    rows["level"][:] = -1  # random views are not on an icosphere
    path = tmp_path_factory.mktemp("p") / "b.h5"
    tb.save_bank(path, "templates", bankgen.objects((1,)), rows, config={}, producer="t")
    assert tb.validate_bank(path) == []
    row = int(rng.integers(0, 3))
    mutate(path, set_row("R_m2c", row, R[row] * scale))
    assert any(f"R_m2c[{row}]: not a rotation" in p for p in tb.validate_bank(path))


@settings(max_examples=15, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(factor=st.sampled_from([1e-3, 1e-2]), row=st.integers(0, 9))
def test_property_metre_translations(bank, factor, row):
    with h5py.File(bank, "r+") as h5:
        original = h5["templates"]["t_m2c"][row]
        h5["templates"]["t_m2c"][row] = original * factor
    try:
        assert any(f"t_m2c[{row}]" in p for p in tb.validate_bank(bank))
    finally:
        mutate(bank, set_row("t_m2c", row, original))
