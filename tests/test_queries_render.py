"""Query-scene mode with Blender: valid query sets from the CLI, measured visibility (spread,
agreement with an independent object-index pass, deterministic re-render), re-sampling and
bounded tries, unreadable backgrounds, test-object guard, shards + merge, template banks of
the training objects, the contact sheet, and Debian's Blender 3.4."""

from __future__ import annotations

import importlib.util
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
        # held-out content and the depth marker are recorded
        cfg = bank.config
        assert cfg["queries"]["photo_pool"] == "train" and cfg["queries"]["depth"] == "scene"
        assert cfg["backgrounds"] == {"photo_pool": "folder", "hdris": [],
                                      "photos": ["p0.png", "p1.png", "p2.png"]}  # used whole
        assert len(cfg["distractors"]) == 8
        assert not [d for d in cfg["distractors"] if "lblock" in d or "dumbbell" in d]
        depth = bank.read("depth_mm")
        assert (depth[mask == 0] > 0).any()  # occluders / clutter: the scene's depth


def test_visibility_spans_030_to_100(query_set):
    with Bank(query_set) as bank:
        fract = bank.read("visib_fract")
    assert fract.min() >= 0.3 - 1e-6
    assert fract.min() < 0.65 and fract.max() > 0.97, fract


def _scene_tools(size=48, **over):
    from blender_templates.config import make_config
    from blender_templates.objects.sources import discover
    from blender_templates.queries.backgrounds import Backgrounds
    from blender_templates.queries.config import distractor_pool, make_query_config
    from blender_templates.queries.scene import QueryScene
    from blender_templates.scene.render import Renderer

    cfg = make_config({"size_px": size, "samples": 4})
    q = make_query_config({"store_index_pass": True, "backgrounds": BACKGROUNDS, **over})
    r = Renderer(cfg, size, size)
    qs = QueryScene(r, distractor_pool(q), q["lights"][1])
    loaded = r.set_object(discover("training:all", [1000])[0])
    qs.prepare_target()
    return cfg, q, qs, loaded, Backgrounds(q)


def test_mesh_distractors_are_the_other_objects_never_the_target_itself(tiny):
    """distractor_meshes: the pool holds every object of the job (its own mesh, pass index
    2 + pool index); a target's scenes show the others only, never its own copy."""
    from blender_templates.config import make_config
    from blender_templates.objects.sources import discover
    from blender_templates.queries.backgrounds import Backgrounds
    from blender_templates.queries.compose import make_scene
    from blender_templates.queries.config import distractor_pool, make_query_config
    from blender_templates.queries.scene import MeshDistractor, QueryScene
    from blender_templates.scene.render import Renderer

    cfg = make_config({"size_px": 48, "samples": 4})
    q = make_query_config({"store_index_pass": True, "backgrounds": BACKGROUNDS,
                           "distractor_meshes": True, "occluders": [1, 1], "clutter": [1, 1],
                           "p_no_occluder": 0.0})
    sources = discover("training:all", [1000, 1007])
    r = Renderer(cfg, 48, 48)
    qs = QueryScene(r, distractor_pool(q), q["lights"][1], sources)
    assert [type(d) for d in qs.pool] == [MeshDistractor] * 2
    assert qs.eligible(1000) == [1] and qs.eligible(1007) == [0]
    loaded = r.set_object(sources[0])
    qs.prepare_target()
    seen = set()
    for i in range(4):
        row, _ = make_scene(qs, Backgrounds(q), loaded, q, cfg, 48, [0, 1000, i])
        seen |= set(np.unique(row["_index"]).tolist())
    assert 1 in seen and 3 in seen and 2 not in seen  # target, 1007's copy, not 1000's


def test_visible_mask_equals_the_rendered_one(query_set):
    """mask_visib agrees with an independent object-index pass of the same render, and a
    deterministic re-render of a written scene reproduces the stored visible mask."""
    from blender_templates.queries.compose import make_scene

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


def _occluded_scene(seed: int):
    """A scene of object 1000 (proc:box:0) with >= 20 occluded target pixels."""
    from blender_templates.queries.compose import make_scene

    cfg, q, qs, loaded, bgs = _scene_tools(p_no_occluder=0.0, occluders=[2, 3])
    assert not {d.kind for d in qs.pool} & {"lblock", "dumbbell"}
    for i in range(8):
        row, _ = make_scene(qs, bgs, loaded, q, cfg, 48, [seed, 1000, i])
        occluded = (row["mask"] > 0) & (row["mask_visib"] == 0)
        if occluded.sum() >= 20:
            return row, qs
    raise AssertionError("no scene with an occluder in front in 8 draws")


def test_scene_depth_shows_the_occluders_and_vsd_of_the_gt_pose_is_zero(tiny):
    """The stored depth is the full scene's: nearer than the target where an occluder hides it
    (the target-only depth, today's, would equal the target's); VSD of the ground-truth pose
    with it is ~0 and its visible set excludes the occluded pixels. The distractors seen in
    the render (object-index pass) are of the allowed kinds."""
    from blender_templates.objects.procedural import make
    from matcher.evaluation.vsd import pose_vsd, render_depth_mm

    row, qs = _occluded_scene(7)
    occluded = (row["mask"] > 0) & (row["mask_visib"] == 0)
    visible = row["mask_visib"] > 0
    depth, target = row["depth_mm"], row["_target_depth_mm"]
    assert ((depth[occluded] > 0) & (depth[occluded] < target[occluded] - 1.0)).mean() > 0.95
    assert np.array_equal(depth[visible], target[visible])
    seen = {int(i) for i in np.unique(row["_index"])} - {0, 1}  # 1 = the target
    assert seen and all(qs.pool[i - 2].kind not in ("lblock", "dumbbell") for i in seen)
    V, F, _ = make("box", 0)
    R, t, K = row["R_m2c"], row["t_m2c"], row["K"]
    assert pose_vsd(V, F, K, R, t, R, t, depth, (48, 48)) < 0.05
    d_gt = render_depth_mm(V, F, K, R, t, (48, 48))
    hidden = (d_gt > 0) & (depth > 0) & (d_gt > depth + 15.0)  # VSD's delta = 15 mm
    assert (hidden & occluded).sum() >= 0.8 * occluded.sum()


def test_vsd_refuses_a_synthetic_query_set_with_target_only_depth(tmp_path, tiny):
    """matcher.eval --vsd: a query set rendered before queries.depth = "scene" (its config
    lacks the key) is refused; the new one is evaluated (GT pose: VSD ~0)."""
    import h5py

    from blender_templates.objects.procedural import make
    from matcher.evaluation.evaluate import EvalError, vsd_errors
    from template_bank.h5util import read_json, write_json

    out = tmp_path / "q.h5"
    proc = run_render([*tiny, "--obj-ids", "1000", "--num-queries", "2", "--size", "32",
                       "--set-query", "p_no_occluder=0", "--out", out])
    assert proc.returncode == 0, proc.stderr
    models = tmp_path / "models"
    models.mkdir()
    V, F, _ = make("box", 0)
    (models / "obj_001000.ply").write_text("\n".join(
        ["ply", "format ascii 1.0", f"element vertex {len(V)}", "property float x",
         "property float y", "property float z", f"element face {len(F)}",
         "property list uchar int vertex_indices", "end_header",
         *[" ".join(map(str, v)) for v in V], *[f"3 {a} {b} {c}" for a, b, c in F]]) + "\n")
    with Bank(out) as bank:
        pred = {"row": np.arange(2), "obj_id": bank.read("obj_id"),
                "pred_R_m2c": bank.read("R_m2c"), "pred_t_m2c": bank.read("t_m2c")}
        assert (vsd_errors(None, bank, pred, models) < 0.05).all()
    old = tmp_path / "old.h5"
    shutil.copy(out, old)
    with h5py.File(old, "r+") as h5:  # the config of a file rendered before the marker
        cfg = read_json(h5["meta"], "config")
        del cfg["queries"]["depth"]
        write_json(h5["meta"], "config", cfg)
    with Bank(old) as bank, pytest.raises(EvalError, match="target rendered alone"):
        vsd_errors(None, bank, pred, models)


@pytest.mark.skipif(importlib.util.find_spec("skimage") is None, reason="no scikit-image")
def test_validation_scenes_take_the_val_photo_pool(tmp_path):
    """--set-query photo_pool=val (the demo's validation scenes): only val photos are used,
    and the bank's config names them."""
    from blender_templates.photos import pool_of

    out = tmp_path / "val.h5"
    proc = run_render(["--mode", "queries", "--models", "training:procedural", "--obj-ids",
                       "1000", "--num-queries", "1", "--size", "32", "--samples", "4",
                       "--quiet", "--backgrounds", "photos", "--set-query", "photo_pool=val",
                       "--out", out])
    assert proc.returncode == 0, proc.stderr
    with Bank(out) as bank:
        rec = bank.config["backgrounds"]
        assert bank.config["queries"]["photo_pool"] == "val" and rec["photo_pool"] == "val"
        assert rec["photos"] and {pool_of(n) for n in rec["photos"]} == {"val"}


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
                          capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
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
