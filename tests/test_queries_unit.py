"""Query-scene mode without Blender: plan / shards, crop cameras, visibility measurement,
training object set and its guard against test objects, procedural shapes, augmentations,
backgrounds."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from blender_templates.config import LINEMOD_K
from blender_templates.errors import InputError
from blender_templates.objects.mesh_source import MeshSource
from blender_templates.objects.sources import discover
from blender_templates.objects.training import is_test_object, load_set, refuse_test_objects
from blender_templates.queries.compose import measure_visibility, touches_border
from blender_templates.queries.config import make_query_config
from blender_templates.queries.job import plan
from blender_templates.queries.sample import inplane_of, sample_camera, sample_scene_camera
from posekit.geometry.crops import virtual_box_crop
from posekit.geometry.poses import project

CUBE = np.array([[x, y, z] for x in (-40, 40) for y in (-30, 30) for z in (-20, 20)], float)


def test_plan_shards_tile_the_global_list():
    full = plan(3, 5)
    assert [g for _, _, g in full] == list(range(15))
    parts = [plan(3, 5, 4, i) for i in range(4)]
    assert sum(parts, []) == full
    assert all(parts)
    with pytest.raises(InputError):
        plan(2, 0)
    with pytest.raises(InputError):
        plan(2, 3, 2, 2)


@pytest.mark.parametrize("crop", ["virtual", "bbox"])
def test_crop_camera_sees_the_object_and_records_its_inplane_angle(crop):
    q = make_query_config({"crop": crop, "inplane_max_deg": 40.0})
    rng = np.random.default_rng(3)
    for _ in range(20):
        R, t, K, inplane = sample_camera(rng, q, 64, CUBE)
        assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) > 0 and t[2] > 0
        centre = project(K, t[None])[0]
        assert (np.abs(centre - 31.5) < 20).all()  # origin near the crop centre (jitter)
        assert 0.0 <= inplane < 360.0
        # the in-plane angle is measured relative to the up-aligned virtual crop
        a = inplane_of(K, R, t, 64)
        assert min(abs(a - inplane), 360 - abs(a - inplane)) < 1e-6
        ang = min(inplane, 360 - inplane)
        assert ang <= 40.0 + 1e-6


def test_virtual_crop_without_jitter_is_the_linemod_crop():
    q = make_query_config({"jitter_shift": 0.0, "jitter_scale": 0.0, "inplane_max_deg": 0.0})
    R, t, K, inplane = sample_camera(np.random.default_rng(0), q, 64, CUBE)
    vc = virtual_box_crop(K, R, t, 64, 200.0, align_up=True)
    assert np.allclose(vc.R_m2c, R, atol=1e-9) and np.allclose(vc.K_crop, K)
    assert inplane == pytest.approx(0.0, abs=1e-9) or inplane == pytest.approx(360.0)


def test_visibility_is_measured_from_the_depth_passes():
    mask = np.zeros((8, 8), np.uint8)
    mask[2:6, 2:6] = 1
    target = np.where(mask > 0, 400.0, 0.0)
    scene = np.full((8, 8), 1e10, np.float32)
    scene[mask > 0] = 0.4
    scene[2:4, 2:6] = 0.3  # an occluder covers the top half
    visib, fract = measure_visibility(mask, target, scene, 1.0)
    assert fract == pytest.approx(0.5) and visib[2:4].sum() == 0 and visib[4:6].sum() == 8
    scene[0, 0] = 0.1  # outside the mask: irrelevant
    assert measure_visibility(mask, target, scene, 1.0)[1] == pytest.approx(0.5)
    assert touches_border(np.pad(np.ones((2, 2), np.uint8), ((0, 6), (3, 3))))
    assert not touches_border(mask)


def test_query_config_refuses_unknown_keys_and_values():
    with pytest.raises(InputError, match="min_visib"):
        make_query_config({"min_visb": 0.2})
    with pytest.raises(InputError):
        make_query_config({"crop": "round"})
    with pytest.raises(InputError):
        make_query_config({"backgrounds": "/no/such/folder"})


def test_training_set_ids_do_not_collide_and_sources_resolve():
    data = load_set()
    ids = [o["obj_id"] for o in data["objects"]]
    assert min(ids) >= 1000 and len(set(ids)) == len(ids)
    for o in data["objects"]:
        assert o["licence"] and o["provenance"]
    sources = discover("training:procedural")
    assert len(sources) >= 8 and all(s.builtin.startswith("proc:") for s in sources)
    assert [s.obj_id for s in discover("training:all", [1000, 1100])] == [1000, 1100]
    with pytest.raises(InputError, match="no training object"):
        discover("training:all", [6])


def test_training_set_refuses_low_ids(tmp_path):
    path = tmp_path / "set.json"
    path.write_text(json.dumps({"objects": [{"obj_id": 6, "name": "cat", "source": "builtin",
                                             "shape": "suzanne", "licence": "x",
                                             "provenance": "x"}]}))
    with pytest.raises(InputError, match="1000"):
        discover(f"training:{path}")


def test_linemod_cat_and_can_are_refused_as_training_objects(tmp_path):
    folder = tmp_path / "lm" / "models"
    folder.mkdir(parents=True)
    for i in (5, 6):
        (folder / f"obj_{i:06d}.ply").write_text("ply\n")
        src = MeshSource(i, "cat", folder / f"obj_{i:06d}.ply")
        assert is_test_object(src)
        with pytest.raises(InputError, match="test object"):
            refuse_test_objects([src])
    path = tmp_path / "set.json"
    path.write_text(json.dumps({"objects": [{"obj_id": 1500, "name": "cat", "source": "file",
                                             "file": "lm/models/obj_000006.ply",
                                             "licence": "x", "provenance": "x"}]}))
    with pytest.raises(InputError, match="test object"):
        discover(f"training:{path}")
    assert not is_test_object(MeshSource(1000, "box", None, "proc:box:0"))


def test_procedural_shapes_are_deterministic_and_centred():
    from blender_templates.objects.procedural import KINDS, make, parse

    for kind in KINDS:
        v, f, c = make(kind, 0)
        v2, f2, c2 = make(kind, 0)
        assert np.array_equal(v, v2) and np.array_equal(f, f2) and np.array_equal(c, c2)
        extent = v.max(0) - v.min(0)
        assert 60 <= extent.max() <= 200 and np.allclose(v.min(0) + v.max(0), 0, atol=1e-6)
        assert f.min() >= 0 and f.max() < len(v) and (c >= 0).all() and (c <= 1).all()
    assert not np.array_equal(make("box", 0)[0], make("box", 1)[0])
    with pytest.raises(ValueError):
        parse("proc:sphere:0")


def test_unreadable_backgrounds_are_named(tmp_path, capsys):
    from PIL import Image

    from blender_templates.photos import folder_images, load_photos

    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
    Image.new("RGB", (40, 30), (200, 10, 10)).save(tmp_path / "ok.png")
    images, names = load_photos(folder_images(tmp_path))
    assert len(images) == 1 and names[0].endswith("ok.png")
    assert "broken.jpg" in capsys.readouterr().err
    (tmp_path / "ok.png").unlink()
    with pytest.raises(InputError, match="broken.jpg"):
        load_photos(folder_images(tmp_path))


# ---------------------------------------------------------------- held-out content
def test_training_distractor_pool_has_no_test_shape(capsys):
    """The demo's unseen test objects 1008 (proc:lblock:0) and 1009 (proc:dumbbell:0): no
    distractor of a training (or test) scene set is an L-block or a dumbbell by default."""
    from blender_templates.objects.procedural import KINDS
    from blender_templates.queries.config import RESERVED_TEST_KINDS, distractor_pool

    assert set(RESERVED_TEST_KINDS) == {"lblock", "dumbbell"}
    for purpose in ("training", "test"):
        q = make_query_config({"purpose": purpose})
        pool = distractor_pool(q)
        assert len(pool) == q["pool_size"]
        kinds = {kind for kind, _ in pool}
        assert kinds == set(KINDS) - {"lblock", "dumbbell"}, kinds
        assert len({seed for _, seed in pool}) == len(pool)
        assert all(seed >= 500 for _, seed in pool)  # no training object's seed
    assert capsys.readouterr().err == ""
    big = distractor_pool(make_query_config({"pool_size": 20, "occluders": [1, 3]}))
    assert not {k for k, _ in big} & {"lblock", "dumbbell"}
    # an explicit choice is honoured, with a warning for training scenes
    q = make_query_config({"distractor_kinds": ["box", "dumbbell"]})
    assert {k for k, _ in distractor_pool(q)} == {"box", "dumbbell"}
    assert "dumbbell" in capsys.readouterr().err
    with pytest.raises(InputError, match="distractor_kinds"):
        make_query_config({"distractor_kinds": ["sphere"]})
    with pytest.raises(InputError, match="distractor_kinds"):
        make_query_config({"distractor_kinds": []})


def test_photo_pools_are_disjoint_and_cover_the_packaged_photos():
    from blender_templates.photos import PHOTO_POOLS, POOLS, packaged_photos, pool_photos

    assert not set(PHOTO_POOLS["val"]) & set(PHOTO_POOLS["test"])
    pools = {pool: set(pool_photos(pool)) for pool in POOLS}
    for a in POOLS:
        for b in POOLS:
            assert a == b or not pools[a] & pools[b], (a, b)
    assert set().union(*pools.values()) == set(packaged_photos()) == set(pool_photos("all"))
    # near-duplicates share a pool
    for pair in (("motorcycle_left.png", "motorcycle_right.png"),
                 ("immunohistochemistry.png", "ihc.png")):
        assert len({next((p for p, n in PHOTO_POOLS.items() if name in n), "train")
                    for name in pair}) == 1
    if importlib.util.find_spec("skimage") is not None:
        assert all(pools.values()), {p: len(v) for p, v in pools.items()}


def test_photo_pool_defaults_by_purpose_and_a_folder_is_used_whole(tmp_path):
    from PIL import Image

    from blender_templates.photos import pool_of
    from blender_templates.queries.backgrounds import Backgrounds
    from blender_templates.queries.config import photo_pool_of

    assert photo_pool_of(make_query_config()) == "train"
    assert photo_pool_of(make_query_config({"purpose": "training"})) == "train"
    assert photo_pool_of(make_query_config({"purpose": "test"})) == "test"
    assert photo_pool_of(make_query_config({"purpose": "test", "photo_pool": "val"})) == "val"
    with pytest.raises(InputError, match="photo_pool"):
        make_query_config({"photo_pool": "holdout"})
    if importlib.util.find_spec("skimage") is not None:
        for purpose, pool in (("training", "train"), ("test", "test")):
            rec = Backgrounds(make_query_config({"purpose": purpose})).record()
            assert rec["photo_pool"] == pool and rec["photos"]
            assert {pool_of(n) for n in rec["photos"]} == {pool}
        rec = Backgrounds(make_query_config({"photo_pool": "val"})).record()
        assert rec["photos"] and {pool_of(n) for n in rec["photos"]} == {"val"}
    # --backgrounds DIR: every image of the folder, whatever the pool (even a test photo name)
    for name in ("chelsea.png", "a.png", "b.jpg"):
        Image.new("RGB", (20, 16), (10, 200, 10)).save(tmp_path / name)
    for pool in ("train", "test", "auto"):
        rec = Backgrounds(make_query_config({"backgrounds": str(tmp_path),
                                             "photo_pool": pool})).record()
        assert rec == {"photo_pool": "folder", "photos": ["a.png", "b.jpg", "chelsea.png"],
                       "hdris": []}


def test_distractors_are_drawn_from_the_eligible_entries_only():
    from blender_templates.queries.config import make_query_config
    from blender_templates.queries.sample import sample_distractors

    q = make_query_config({"occluders": [2, 2], "clutter": [2, 2], "p_no_occluder": 0.0})
    K = np.array([[300.0, 0, 112], [0, 300.0, 112], [0, 0, 1]])
    R, t = np.eye(3), np.array([0.0, 0.0, 500.0])
    for seed in range(20):
        got = sample_distractors(np.random.default_rng(seed), q, R, t, K, 224, 60.0,
                                 [50.0] * 6, eligible=[1, 4, 5])
        assert len(got) == 3 and {p["pool"] for p in got} == {1, 4, 5}
    # without eligible: the same draws as before the option existed (any of the pool)
    a = sample_distractors(np.random.default_rng(3), q, R, t, K, 224, 60.0, [50.0] * 6)
    assert len(a) == 4 and len({p["pool"] for p in a}) == 4


def test_source_camera_shares_the_crop_cameras_centre_and_crops_to_it():
    """The full-frame camera of a scene (``sample_scene_camera``) sees what its crop shows:
    same camera centre, and its virtual-box crop is the crop camera's pose (no roll, no
    jitter)."""
    q = make_query_config({"inplane_max_deg": 0.0, "jitter_shift": 0.0, "jitter_scale": 0.0})
    for seed in range(5):
        R, t, K, _, R_src, t_src = sample_scene_camera(np.random.default_rng(seed), q, 64, CUBE)
        np.testing.assert_allclose(-R.T @ t, -R_src.T @ t_src, atol=1e-9)  # centre, mm
        vc = virtual_box_crop(np.array(LINEMOD_K), R_src, t_src, 64, q["box_side_mm"])
        np.testing.assert_allclose(vc.R_m2c, R, atol=1e-9)
        np.testing.assert_allclose(vc.K_crop, K, atol=1e-9)
        assert sample_camera(np.random.default_rng(seed), q, 64, CUBE)[0] == pytest.approx(R)
