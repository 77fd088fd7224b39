"""``matcher.prepare --dataset bop`` (any BOP folder) and ``--definition`` (a user's file), on
synthetic BOP folders written by bopgen: rows, targets, crop geometry, bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from bopgen import K_LM, R_FRONT, write_models_info, write_png, write_scene

import template_bank as tb
from matcher.data.cli import main
from posekit.datasets import definitions_dir, load_definition_file
from posekit.geometry.crops import bbox_crop, virtual_box_crop, warp_points

K = np.array(K_LM).reshape(3, 3)
Z_MM = 1000.0
SYM_DISCRETE = [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]
SYM_Z = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
# (scene_id, im_id) -> instances (obj_id, origin pixel (u, v), box (w, h) odd, visib_fract)
FRAMES = {
    (1, 0): [(1, (200, 150), (81, 51), 1.0), (2, (420, 300), (61, 91), 0.8)],
    (1, 1): [(1, (160, 240), (71, 71), 0.9), (1, (480, 240), (71, 71), 0.3),
             (2, (320, 100), (51, 51), 1.0)],
    (2, 3): [(2, (330, 250), (91, 61), 1.0)],
}
ALL = sorted((obj, s, im, i) for (s, im), insts in FRAMES.items()
             for i, (obj, *_) in enumerate(insts))


def _t(uv) -> list[float]:
    """The translation (mm) whose origin projects exactly onto pixel ``uv`` at Z_MM."""
    return [(uv[0] - K[0, 2]) * Z_MM / K[0, 0], (uv[1] - K[1, 2]) * Z_MM / K[1, 1], Z_MM]


def _bbox(uv, wh) -> list[int]:
    return [uv[0] - (wh[0] - 1) // 2, uv[1] - (wh[1] - 1) // 2, wh[0], wh[1]]


def _visible_columns(wh, visib: float) -> int:
    return max(1, round(wh[0] * visib))


def _visib_fract(wh, visib: float) -> float:
    """The visible fraction of the masks written: the box's first columns are visible."""
    return _visible_columns(wh, visib) / wh[0]


def _write_frame(scene_dir: Path, im_id: int, insts) -> None:
    """Noise background (< 90), each instance a grey (100) box, a white 5x5 marker on its
    origin's pixel; per instance the full mask (the box) and the visible mask (its left part)."""
    rgb = np.random.default_rng(im_id).integers(0, 90, (480, 640, 3), dtype=np.uint8)
    for inst_id, (_, uv, wh, visib) in enumerate(insts):
        x, y, w, h = _bbox(uv, wh)
        mask = np.zeros((480, 640), np.uint8)
        mask[y:y + h, x:x + w] = 255
        rgb[mask > 0] = 100
        write_png(scene_dir / "mask" / f"{im_id:06d}_{inst_id:06d}.png", mask)
        mask[:, x + _visible_columns(wh, visib):] = 0
        write_png(scene_dir / "mask_visib" / f"{im_id:06d}_{inst_id:06d}.png", mask)
    for _, uv, _, _ in insts:
        rgb[uv[1] - 2:uv[1] + 3, uv[0] - 2:uv[0] + 3] = 255
    write_png(scene_dir / "rgb" / f"{im_id:06d}.png", rgb)


def make_bop(root: Path, split: str = "test") -> Path:
    """A BOP folder: objects 1 (named) and 2 (discrete symmetry), two scenes, six instances."""
    write_models_info(root / "models", {1: {"diameter": 120.0, "name": "widget"},
                                        2: {"diameter": 90.0, "symmetries_discrete": SYM_DISCRETE}})
    for scene_id in sorted({s for s, _ in FRAMES}):
        frames = {im: insts for (s, im), insts in FRAMES.items() if s == scene_id}
        gt = {im: [{"cam_R_m2c": R_FRONT, "cam_t_m2c": _t(uv), "obj_id": obj}
                   for obj, uv, _, _ in insts] for im, insts in frames.items()}
        info = {im: [{"bbox_obj": _bbox(uv, wh), "visib_fract": _visib_fract(wh, v)}
                     for _, uv, wh, v in insts] for im, insts in frames.items()}
        scene = write_scene(root / split, scene_id, gt, gt_info=info)
        for im, insts in frames.items():
            _write_frame(scene, im, insts)
    return root


@pytest.fixture(scope="module")
def bop(tmp_path_factory) -> Path:
    return make_bop(tmp_path_factory.mktemp("bop") / "mydata")


def _run(capsys, *args) -> tuple[int, str]:
    code = main([str(a) for a in args] + ["--quiet"])
    out = capsys.readouterr()
    return code, out.out + out.err


def _bop_args(root, out, *extra) -> list:
    return ["--dataset", "bop", "--root", root, "--size", "64", "--out", out, *extra]


def _keys(bank) -> list[tuple]:
    cols = [bank.read(k).tolist() for k in ("obj_id", "scene_id", "im_id", "inst_id")]
    return list(zip(*cols, strict=True))


def test_every_instance_is_a_row(bop, tmp_path, capsys):
    out = tmp_path / "q.h5"
    code, text = _run(capsys, *_bop_args(bop, out))
    assert code == 0, text
    with tb.load_bank(out) as bank:
        assert _keys(bank) == ALL
        assert bank.object_ids == [1, 2]
        assert bank.object(1).name == "widget" and bank.object(2).name == "obj_000002"
        assert bank.object(1).diameter_mm == 120.0 and bank.object(1).symmetry == {}
        assert bank.object(2).symmetry == {"symmetries_discrete": SYM_DISCRETE}
        expected = [_visib_fract(*FRAMES[(s, im)][i][2:]) for _, s, im, i in ALL]
        np.testing.assert_allclose(bank.read("visib_fract"), expected, rtol=1e-6)
        assert min(expected) < 0.4 and bank.read("mask_visib").sum() < bank.read("mask").sum()
        config = bank.config
    assert config["dataset"] == "bop" and config["root"] == str(bop.resolve())
    assert config["split_dir"] == str((bop / "test").resolve())
    assert config["crop"] == {"method": "virtual_box", "size_px": 64, "box_side_mm": 200.0,
                              "align_up": True}
    assert config["split"] is None and config["purpose"] == "test"
    assert tb.validate_bank(out) == []
    # --obj-ids still filters
    code, text = _run(capsys, *_bop_args(bop, tmp_path / "o2.h5", "--obj-ids", "2"))
    assert code == 0, text
    with tb.load_bank(tmp_path / "o2.h5") as bank:
        assert _keys(bank) == [k for k in ALL if k[0] == 2]


def test_targets_keep_only_their_instances(bop, tmp_path, capsys):
    targets = tmp_path / "test_targets_bop19.json"
    # image (1, 1) holds two instances of object 1: one is listed, the more visible (inst 0)
    targets.write_text(json.dumps([{"im_id": 0, "obj_id": 2, "inst_count": 1, "scene_id": 1},
                                   {"im_id": 1, "obj_id": 1, "inst_count": 1, "scene_id": 1},
                                   {"im_id": 3, "obj_id": 2, "inst_count": 1, "scene_id": 2}]))
    out = tmp_path / "t.h5"
    code, text = _run(capsys, *_bop_args(bop, out, "--targets", targets))
    assert code == 0, text
    with tb.load_bank(out) as bank:
        assert _keys(bank) == [(1, 1, 1, 0), (2, 1, 0, 1), (2, 2, 3, 0)]
        assert bank.config["targets"] == str(targets)


def _marker_centroid(rgb: np.ndarray) -> np.ndarray:
    """Centroid (u, v) of the white marker: the intensity above the object's grey 100."""
    weight = np.clip(rgb.astype(np.float64).mean(axis=-1) - 100.0, 0, None)
    ys, xs = np.mgrid[:rgb.shape[0], :rgb.shape[1]]
    return np.array([(weight * xs).sum(), (weight * ys).sum()]) / weight.sum()


@pytest.mark.parametrize("side", [None, 300.0])
def test_virtual_crop_centres_the_object_origin(bop, tmp_path, capsys, side):
    out = tmp_path / "v.h5"
    extra = ["--crop", "virtual"] + (["--box-side-mm", side] if side else [])
    code, text = _run(capsys, *_bop_args(bop, out, *extra))
    assert code == 0, text
    centre = (64 - 1) / 2
    with tb.load_bank(out) as bank:
        assert bank.config["crop"]["box_side_mm"] == (side or 200.0)
        for row, (_obj, s, im, i) in enumerate(ALL):
            _, uv, wh, _ = FRAMES[(s, im)][i]
            crop = virtual_box_crop(K, np.reshape(R_FRONT, (3, 3)), _t(uv), 64, side or 200.0)
            r = bank.row(row)
            np.testing.assert_allclose(r["K"], crop.K_crop, atol=1e-9)
            np.testing.assert_allclose(r["R_m2c"], crop.R_m2c, atol=1e-9)
            np.testing.assert_allclose(r["t_m2c"], [0, 0, np.linalg.norm(_t(uv))], atol=1e-9)
            # the marker on the object origin's pixel lands on the crop centre
            np.testing.assert_allclose(_marker_centroid(r["rgb"]), [centre, centre], atol=0.25)
            # the mask (the GT box) lies where the crop's homography maps the box's corners
            x, y, w, h = _bbox(uv, wh)
            corners = warp_points(crop.H, np.array([[x - 0.5, y - 0.5], [x + w - 0.5, y - 0.5],
                                                    [x - 0.5, y + h - 0.5],
                                                    [x + w - 0.5, y + h - 0.5]]))
            ys, xs = np.nonzero(r["mask"])
            np.testing.assert_allclose([xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5,
                                        ys.max() + 0.5],
                                       [*corners.min(axis=0), *corners.max(axis=0)], atol=1.0)


def test_bbox_crop_fills_the_square_with_the_gt_box(bop, tmp_path, capsys):
    out = tmp_path / "b.h5"
    code, text = _run(capsys, *_bop_args(bop, out, "--crop", "bbox"))
    assert code == 0, text
    with tb.load_bank(out) as bank:
        assert bank.config["crop"]["method"] == "bbox"
        for row, (_obj, s, im, i) in enumerate(ALL):
            _, uv, wh, _ = FRAMES[(s, im)][i]
            crop = bbox_crop(K, _bbox(uv, wh), 64)
            r = bank.row(row)
            np.testing.assert_allclose(r["K"], crop.K_crop, atol=1e-9)
            np.testing.assert_allclose(r["R_m2c"], np.reshape(R_FRONT, (3, 3)))  # source pose
            np.testing.assert_allclose(r["t_m2c"], _t(uv))
            ys, xs = np.nonzero(r["mask"])
            long_, short = (xs, ys) if wh[0] >= wh[1] else (ys, xs)
            assert long_.min() == 0 and long_.max() == 63  # the box's long side spans the crop
            assert abs((short.max() - short.min() + 1) - 64 * min(wh) / max(wh)) <= 1.5
            assert abs((short.max() + short.min()) / 2 - 31.5) <= 1.0  # centred
            np.testing.assert_allclose(_marker_centroid(r["rgb"]), [31.5, 31.5], atol=0.25)
    assert tb.validate_bank(out) == []


def test_other_split_folder(tmp_path, capsys):
    root = make_bop(tmp_path / "d", split="val")
    out = tmp_path / "val.h5"
    code, text = _run(capsys, *_bop_args(root, out, "--split-dir", "val"))
    assert code == 0, text
    with tb.load_bank(out) as bank:
        assert len(bank) == len(ALL) and bank.config["split_dir"] == str((root / "val").resolve())


def _lm_copy(tmp_path, **changes) -> Path:
    raw = json.loads((definitions_dir() / "lm.json").read_text())
    raw.update(changes)
    path = tmp_path / "my_lm.json"
    path.write_text(json.dumps(raw))
    return path


def test_definition_file_is_a_modified_lm(bop, tmp_path, capsys):
    raw = json.loads((definitions_dir() / "lm.json").read_text())
    objects = [dict(o, name="my_ape") if o["obj_id"] == 1 else o for o in raw["objects"]]
    path = _lm_copy(tmp_path, objects=objects, splits={"mysplit": {"unseen": [1, 2]}})
    out = tmp_path / "d.h5"
    code, text = _run(capsys, "--definition", path, "--root", bop, "--split", "mysplit",
                      "--size", "64", "--out", out)
    assert code == 0, text
    with tb.load_bank(out) as bank:  # the lm protocol: every frame of the unseen objects
        assert _keys(bank) == ALL
        assert bank.object(1).name == "my_ape" and bank.object(2).name == "benchvise"
        assert bank.object(2).symmetry == {}  # lm: the definition's (protocol) symmetries
        config = bank.config
    assert config["dataset"] == "lm" and config["split"] == "mysplit"
    assert config["definition"]["path"] == str(path.resolve())
    # the file's camera is the one checked
    camera = dict(raw["camera"], width=320)
    code, text = _run(capsys, "--definition", _lm_copy(tmp_path, camera=camera,
                                                      splits={"s": {"unseen": [1]}}),
                      "--root", bop, "--size", "64", "--out", tmp_path / "c.h5")
    assert code == 2 and "image is 640x480, the dataset's camera is 320x480" in text


def test_definition_file_of_another_name(bop, tmp_path, capsys):
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({
        "name": "mine", "objects": [{"obj_id": 1, "name": "a", "symmetry": SYM_Z},
                                    {"obj_id": 2, "name": "b"}],
        "splits": {"s": {"unseen": [2]}}, "seen_holdout": {"frames_per_object": 2, "seed": 0},
        "camera": {"width": 640, "height": 480}, "crop": {"method": "bbox"}}))
    assert load_definition_file(path).unseen("s") == [2]
    rows = {}
    for test_set in ("unseen", "seen", "train"):
        out = tmp_path / f"{test_set}.h5"
        which = ["--train"] if test_set == "train" else ["--test-set", test_set]
        code, text = _run(capsys, "--definition", path, "--root", bop, *which, "--size", "64",
                          "--out", out)
        assert code == 0, text
        with tb.load_bank(out) as bank:
            rows[test_set] = _keys(bank)
            assert bank.config["crop"]["method"] == "bbox"
            if test_set == "unseen":  # b: no symmetry in the definition -> models_info's
                assert bank.object(2).symmetry == {"symmetries_discrete": SYM_DISCRETE}
            else:
                assert bank.object(1).symmetry == SYM_Z and bank.object(1).name == "a"
    assert rows["unseen"] == [k for k in ALL if k[0] == 2]
    assert len(rows["seen"]) == 2 and len(rows["train"]) == 1  # holdout of 2 of 3 frames
    assert sorted(rows["seen"] + rows["train"]) == [k for k in ALL if k[0] == 1]


def test_definition_without_splits_tests_every_object(bop, tmp_path, capsys):
    path = tmp_path / "plain.json"
    path.write_text(json.dumps({"name": "plain", "objects": [{"obj_id": 1}, {"obj_id": 2}],
                                "crop": {"method": "virtual_box", "box_side_mm": 250.0}}))
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps([{"im_id": 1, "obj_id": 1, "inst_count": 1, "scene_id": 1}]))
    out = tmp_path / "p.h5"
    code, text = _run(capsys, "--definition", path, "--root", bop, "--targets", targets,
                      "--size", "64", "--out", out)
    assert code == 0, text
    with tb.load_bank(out) as bank:  # the O-LM rule: every instance of the listed images
        assert _keys(bank) == [(1, 1, 1, 0), (1, 1, 1, 1)]
        assert bank.config["test_set"] == "all" and bank.config["crop"]["box_side_mm"] == 250.0
        assert bank.object(1).diameter_mm == 120.0  # models_info's
    code, text = _run(capsys, "--definition", path, "--root", bop, "--test-set", "seen",
                      "--out", tmp_path / "s.h5")
    assert code == 2 and "the definition has no splits" in text


def _bad_case(case: str, bop: Path, tmp_path: Path, out: Path) -> tuple[list, str]:
    """(arguments, regular expression the message must match) of one bad input."""
    targets, defn = tmp_path / "targets.json", tmp_path / "def.json"
    if case == "no_models_info":
        (tmp_path / "nomodels" / "test").mkdir(parents=True)
        root = tmp_path / "nomodels"
        return _bop_args(root, out), f"no models_info.json in {root / 'models'}"
    if case == "unknown_crop":
        return _bop_args(bop, out, "--crop", "square"), "--crop 'square': expected one of"
    if case == "crop_with_lm":
        return (["--dataset", "lm", "--root", bop, "--split", "split1", "--crop", "bbox",
                 "--out", out], "--crop applies to --dataset bop")
    if case == "split_with_bop":
        return (_bop_args(bop, out, "--split", "split1", "--min-visib", "0"),
                "--split, --min-visib: the bop dataset has no protocol")
    if case == "box_side_with_bbox":
        return (_bop_args(bop, out, "--crop", "bbox", "--box-side-mm", "100"),
                "--box-side-mm applies to virtual-box crops")
    if case in ("targets_bop24", "targets_dict", "targets_not_json", "targets_count"):
        targets.write_text({
            "targets_bop24": json.dumps([{"scene_id": 1, "im_id": 0}]),
            "targets_dict": json.dumps({"1": [{"im_id": 0, "obj_id": 1}]}),
            "targets_not_json": "scene_id,im_id\n1,0\n",
            "targets_count": json.dumps([{"scene_id": 1, "im_id": 0, "obj_id": 1,
                                          "inst_count": 3}])}[case])
        expect = {"targets_not_json": "not valid JSON",
                  "targets_count": "scene 1 image 0 lists 3 instances of object 1"}.get(
            case, "expected a list of")
        return _bop_args(bop, out, "--targets", targets), f"{targets}: {expect}"
    if case == "definition_keys":
        defn = _lm_copy(tmp_path, protocol="lm")
        expect = f"{defn}: unknown keys \\['protocol'\\]"
    elif case == "definition_not_json":
        defn.write_text("{'name': 'lm'")
        expect = f"{defn}: not valid JSON"
    elif case == "definition_missing":
        expect = f"{defn}: definition file not found"
    elif case == "definition_bad_crop":
        defn = _lm_copy(tmp_path, crop={"method": "circle"})
        expect = f"{defn}: crop method 'circle'"
    return (["--definition", defn, "--root", bop, "--split", "split1", "--out", out],
            expect.replace(".", "\\."))


@pytest.mark.parametrize("case", [
    "no_models_info", "unknown_crop", "crop_with_lm", "split_with_bop", "box_side_with_bbox",
    "targets_bop24", "targets_dict", "targets_not_json", "targets_count", "definition_keys",
    "definition_not_json", "definition_missing", "definition_bad_crop"])
def test_bad_input_exits_2_and_writes_nothing(bop, tmp_path, capsys, case):
    out = tmp_path / "q.h5"
    args, expect = _bad_case(case, bop, tmp_path, out)
    code, text = _run(capsys, *args)
    assert code == 2
    assert text.startswith("matcher.prepare: error: ") and text.count("\n") == 1, text
    assert re.search(expect, text), text
    assert not out.exists() and not tb.writer.partial_path(out).exists()


def test_bop_mini_lm_as_any_bop_dataset(tmp_path, capsys):
    from conftest import SHARED

    root = SHARED / "data" / "bop_mini" / "lm"
    if not root.is_dir():
        pytest.skip(f"{root} not present (reference data of the project's team)")
    out = tmp_path / "mini.h5"
    code, text = _run(capsys, *_bop_args(root, out))
    assert code == 0, text
    with tb.load_bank(out) as bank:
        assert bank.read("obj_id").tolist() == [6, 6, 6]
        assert bank.read("im_id").tolist() == [0, 32, 500]
        assert bank.object(6).name == "obj_000006"
    assert tb.validate_bank(out) == []
