"""The out-of-family object set (posekit/datasets/unseen_objects.json): families split, provenance
complete, the file in step with its generator, and a textured robosuite mesh that renders."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from posekit.datasets import data_file, load_json

ROOT = Path(__file__).resolve().parents[1]
SET = data_file("unseen_objects.json")


def _data() -> dict:
    return json.loads(SET.read_text())


def test_the_file_is_what_its_generator_writes():
    sys.path.insert(0, str(ROOT / "datasets"))
    try:
        import unseen_objects
    finally:
        sys.path.pop(0)
    assert _data() == json.loads(json.dumps(unseen_objects.build()))


def test_no_family_spans_two_sets_and_none_is_a_training_family():
    data = _data()
    by_id = {o["obj_id"]: o for o in data["objects"]}
    val, test = data["split"]["val"], data["split"]["test"]
    assert set(val) | set(test) == set(by_id) and not set(val) & set(test)
    fam = {s: {by_id[i]["family"] for i in ids} for s, ids in (("val", val), ("test", test))}
    assert not fam["val"] & fam["test"]
    # both sets mix textured and untextured objects
    for ids in (val, test):
        assert {by_id[i]["textured"] for i in ids} == {True, False}
    training = load_json("training_objects.json")
    train_files = {o.get("file") for o in training["objects"]}
    assert not train_files & {o["file"] for o in data["objects"]}
    assert min(by_id) >= data["id_min"] > max(o["obj_id"] for o in training["objects"])
    for o in data["objects"]:
        assert o["licence"] and o["provenance"] and o["install"], o["name"]


@pytest.mark.skipif(importlib.util.find_spec("robosuite") is None
                    or importlib.util.find_spec("bpy") is None,
                    reason="needs robosuite's meshes (pip install --no-deps robosuite) and bpy")
def test_a_textured_robosuite_object_renders_with_its_texture(tmp_path):
    import numpy as np

    from template_bank import Bank

    out = tmp_path / "cereal.h5"
    cmd = [sys.executable, str(ROOT / "scripts" / "render.py"), "--models",
           f"training:{SET}", "--obj-ids", "3003", "--preset", "custom", "--level", "0",
           "--hemisphere", "upper", "--size", "64", "--samples", "4", "--quiet", "--out",
           str(out)]
    import subprocess

    assert subprocess.run(cmd, cwd=ROOT, capture_output=True).returncode == 0
    with Bank(out) as b:
        rgb, mask = b.read("rgb"), b.read("mask").astype(bool)
    assert len(rgb) == 6
    inside = rgb[mask].astype(float)
    # the cereal box's printed texture: saturated red / yellow pixels, not a grey default
    sat = inside.max(1) - inside.min(1)
    assert np.mean(sat > 80) > 0.2 and inside[:, 0].mean() > inside[:, 2].mean() + 20
