"""Query-scene mode with Blender: valid query sets from the CLI, measured visibility (spread,
agreement with an independent object-index pass, deterministic re-render), re-sampling and
bounded tries, unreadable backgrounds, test-object guard, shards + merge, template banks of
the training objects, the contact sheet, and Debian's Blender 3.4."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image
from test_render_util import ROOT, SCRIPT, needs_bpy, run_render, validate, write_box

from template_bank import Bank, merge_banks

pytestmark = [pytest.mark.render, needs_bpy]
BACKGROUNDS = None  # a folder of generated photos (independent of the installed packages)


def _backgrounds(root) -> str:
    global BACKGROUNDS
    if BACKGROUNDS is None:
        folder = root / "photos"
        folder.mkdir(parents=True, exist_ok=True)
        rng = np.random.default_rng(0)
        for i in range(3):
            y, x = np.mgrid[0:120, 0:160]
            base = rng.uniform(0, 255, 3)
            img = (base + 60 * np.sin(x[..., None] / (5 + 4 * i) + rng.uniform(0, 6, 3))
                   + 40 * np.cos(y[..., None] / (7 + 3 * i)))
            Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(folder / f"p{i}.png")
        BACKGROUNDS = str(folder)
    return BACKGROUNDS


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> list[str]:
    bg = _backgrounds(tmp_path_factory.getbasetemp())
    return ["--mode", "queries", "--models", "training:procedural", "--size", "48", "--samples",
            "4", "--quiet", "--backgrounds", bg]


def _keys(bank: Bank) -> list[tuple]:
    cols = [bank.read(n) for n in ("obj_id", "scene_id", "im_id", "inst_id")]
    return list(zip(*(c.tolist() for c in cols), strict=True))


@pytest.fixture(scope="module")
def query_set(tmp_path_factory, tiny):
    out = tmp_path_factory.mktemp("q") / "queries.h5"
    proc = run_render([*tiny, "--obj-ids", "1000,1007", "--num-queries", "8", "--out", out])
    assert proc.returncode == 0, proc.stderr
    return out


def test_query_set_validates_with_all_fields(query_set):
    check = validate(query_set)
    assert check.returncode == 0 and "OK" in check.stdout, check.stdout + check.stderr
    with Bank(query_set) as bank:
        assert bank.kind == "queries" and bank.object_ids == [1000, 1007]
        for name in ("rgb", "mask", "mask_visib", "depth", "inplane_deg", "visib_fract",
                     "crop_flags", "scene_id"):
            assert name in bank.fields
        keys = _keys(bank)
        assert len(set(keys)) == len(keys) == 16
        assert bank.read("obj_id").tolist() == [1000] * 8 + [1007] * 8
        assert bank.read("scene_id").tolist() == list(range(16))
        mask, visib = bank.read("mask"), bank.read("mask_visib")
        assert (visib <= mask).all() and (mask.sum(axis=(1, 2)) > 20).all()
        fract = bank.read("visib_fract")
        assert np.allclose(fract, visib.sum(axis=(1, 2)) / mask.sum(axis=(1, 2)), atol=1e-6)
        rgb = bank.read("rgb")
        outside = rgb[mask == 0]
        assert outside.mean() > 10  # a photo behind the object, not black


def test_visibility_spans_030_to_100(query_set):
    with Bank(query_set) as bank:
        fract = bank.read("visib_fract")
    assert fract.min() >= 0.3 - 1e-6
    assert fract.min() < 0.65 and fract.max() > 0.97, fract


def _scene_tools(size=48, **over):
    from blender_templates.config import make_config
    from blender_templates.qconfig import distractor_pool
    from blender_templates.qscene import QueryScene
    from blender_templates.queries import _Backgrounds, make_query_config
    from blender_templates.render import Renderer
    from blender_templates.sources import discover

    cfg = make_config({"size_px": size, "samples": 4})
    q = make_query_config({"store_index_pass": True, "backgrounds": BACKGROUNDS, **over})
    r = Renderer(cfg, size, size)
    qs = QueryScene(r, distractor_pool(q), q["lights"][1])
    loaded = r.set_object(discover("training:all", [1000])[0])
    qs.prepare_target()
    return cfg, q, qs, loaded, _Backgrounds(q)


def test_visible_mask_equals_the_rendered_one(query_set):
    """mask_visib agrees with an independent object-index pass of the same render, and a
    deterministic re-render of a written scene reproduces the stored visible mask."""
    from blender_templates.queries import make_scene

    cfg, q, qs, loaded, bgs = _scene_tools()
    with Bank(query_set) as bank:
        stored = bank.read("mask_visib", slice(0, 4))
        stored_fract = bank.read("visib_fract", slice(0, 4))
    for i in range(4):
        row, _ = make_scene(qs, bgs, loaded, q, cfg, 48, [0, 1000, i])
        index_visible = (row["mask"] > 0) & (row["_index"] == 1)
        ours = row["mask_visib"] > 0
        iou = (index_visible & ours).sum() / (index_visible | ours).sum()
        assert iou > 0.95, (i, iou)
        same = (row["mask_visib"] == stored[i]).mean()
        assert same > 0.995 and abs(float(row["visib_fract"]) - stored_fract[i]) < 0.02


def test_occluded_scenes_are_resampled_and_tries_are_bounded(tmp_path, tiny):
    out = tmp_path / "vis.h5"
    proc = run_render([*tiny, "--obj-ids", "1000", "--num-queries", "4", "--min-visib", "0.9",
                       "--out", out])
    assert proc.returncode == 0, proc.stderr
    assert "re-sampled" in proc.stdout and " 0 scenes re-sampled" not in proc.stdout
    with Bank(out) as bank:
        assert bank.read("visib_fract").min() >= 0.9
    proc = run_render([*tiny, "--obj-ids", "1000", "--num-queries", "2", "--set-query",
                       "min_mask_frac=0.99", "--set-query", "max_tries=3", "--out", out,
                       "--overwrite"])
    assert proc.returncode == 2
    assert "after 3 tries" in proc.stderr and "too small" in proc.stderr
    assert not out.exists() or out.stat().st_size > 0  # the previous file is kept as it was
    assert not (tmp_path / "vis.h5.partial").exists()


def test_unreadable_background_is_named(tmp_path, tiny):
    folder = tmp_path / "bg"
    folder.mkdir()
    (folder / "broken.png").write_bytes(b"\x89PNG nope")
    Image.new("RGB", (64, 48), (30, 120, 200)).save(folder / "sky.png")
    out = tmp_path / "q.h5"
    proc = run_render([*tiny, "--obj-ids", "1000", "--num-queries", "1", "--backgrounds",
                       folder, "--out", out])
    assert proc.returncode == 0 and "broken.png" in proc.stderr, proc.stderr
    (folder / "sky.png").unlink()
    proc = run_render([*tiny, "--obj-ids", "1000", "--num-queries", "1", "--backgrounds",
                       folder, "--out", out, "--overwrite"])
    assert proc.returncode == 2 and "broken.png" in proc.stderr


def test_linemod_test_objects_are_refused(tmp_path):
    folder = tmp_path / "lm" / "models"
    folder.mkdir(parents=True)
    write_box(folder / "obj_000006.ply")
    proc = run_render(["--mode", "queries", "--models", folder, "--obj-ids", "6", "--size",
                       "48", "--out", tmp_path / "q.h5"])
    assert proc.returncode == 2 and "test object" in proc.stderr, proc.stderr
    assert "--test-set" in proc.stderr
    out = tmp_path / "test_q.h5"  # a synthetic test set of a test object is allowed, marked
    proc = run_render(["--mode", "queries", "--models", folder, "--obj-ids", "6", "--size",
                       "48", "--samples", "4", "--num-queries", "1", "--backgrounds", "none",
                       "--test-set", "--quiet", "--out", out])
    assert proc.returncode == 0, proc.stderr
    with Bank(out) as bank:
        assert bank.config["queries"]["purpose"] == "test" and bank.read("obj_id").tolist() == [6]


def test_shards_merge_into_the_single_run_set(tmp_path, query_set, tiny):
    shards = []
    for i in range(2):
        out = tmp_path / f"s{i}.h5"
        proc = run_render([*tiny, "--obj-ids", "1000,1007", "--num-queries", "8",
                           "--num-shards", "2", "--shard-index", str(i), "--out", out])
        assert proc.returncode == 0, proc.stderr
        shards.append(out)
    merged = tmp_path / "merged.h5"
    merge_banks(merged, shards)
    assert validate(merged).returncode == 0
    with Bank(merged) as a, Bank(query_set) as b:
        assert _keys(a) == _keys(b)
        assert (a.read("mask_visib") == b.read("mask_visib")).mean() > 0.995
        assert np.allclose(a.read("R_m2c"), b.read("R_m2c"))


def test_template_bank_of_training_objects_and_contact_sheet(tmp_path, query_set):
    bank = tmp_path / "bank.h5"
    proc = run_render(["--models", "training:procedural", "--obj-ids", "1000,1007",
                       "--preset", "custom", "--level", "2", "--hemisphere", "upper",
                       "--size", "48", "--samples", "4", "--quiet", "--out", bank])
    assert proc.returncode == 0, proc.stderr
    sheet = tmp_path / "sheet.png"
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "query_contact_sheet.py"),
                           str(query_set), str(bank), str(sheet), "--max", "6"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert Image.open(sheet).size[0] > 100
    import json

    summary = json.loads(sheet.with_suffix(".json").read_text())
    assert summary["max_view_angle_deg"] < 20.0  # level-2 views: ~17 deg apart


@pytest.mark.skipif(shutil.which("blender", path="/usr/bin") is None,
                    reason="Debian's blender is not installed")
def test_query_mode_runs_in_blender_34(tmp_path):
    out = tmp_path / "q34.h5"
    env = {**os.environ, "PATH": "/usr/bin:" + os.environ.get("PATH", "")}
    proc = subprocess.run(["/usr/bin/blender", "--background", "--python", str(SCRIPT), "--",
                           "--mode", "queries", "--models", "training:procedural", "--obj-ids",
                           "1000", "--num-queries", "2", "--size", "32", "--samples", "4",
                           "--backgrounds", "hdri", "--no-augment", "--quiet", "--out",
                           str(out)], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=180)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert validate(out).returncode == 0


def test_bbox_crop_and_resume(tmp_path, tiny):
    out = tmp_path / "bbox.h5"
    args = [*tiny, "--obj-ids", "1002", "--num-queries", "3", "--crop", "bbox", "--scene-seed",
            "2", "--out", out]
    proc = run_render(args)
    assert proc.returncode == 0, proc.stderr
    assert validate(out).returncode == 0
    with Bank(out) as bank:
        assert bank.read("scene_id").tolist() == [200000, 200001, 200002]  # 100000 * seed + i
        K = bank.read("K")
        assert not np.allclose(K[:, 0, 2], 23.5)  # the box centre, not the object origin
    proc = run_render([*args, "--resume"])
    assert proc.returncode == 0 and "(0 rendered now" in proc.stdout, proc.stdout + proc.stderr
