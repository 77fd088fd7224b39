"""matcher.detect and matcher.predict without a box: a toy object's bank (scripts/toy_object.py,
real HDF5) and the shipped network; the photo is one of the bank's views, scaled and pasted at a
known box over a smooth noisy background, so the answer is known. Bad inputs exit 2 naming the
argument, with nothing written; a photo without the object is an empty result and exit 0."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
cv2 = pytest.importorskip("cv2")
if not hasattr(cv2, "linemod"):
    pytest.skip("needs OpenCV's contrib build (cv2.linemod)", allow_module_level=True)

from PIL import Image  # noqa: E402

from matcher.detection.boxes import iou  # noqa: E402
from matcher.detection.cli import main as detect_main  # noqa: E402
from matcher.prediction.cli import main as predict_main  # noqa: E402
from template_bank import Bank  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
K_TEXT = "572.4114,573.57043,325.2611,242.04899"
SCALE = 0.8  # the pasted view's scale: the object ~ 400 / 0.8 * 572 / 448 = 638 mm away
DISTANCE = "450,900"


def _background(rng) -> np.ndarray:
    """A smooth colour gradient with noise (no straight edges), 640 x 480."""
    yy, xx = np.mgrid[0:480, 0:640] / 640.0
    base = np.stack([90 + 60 * xx, 110 + 40 * yy, 80 + 50 * (xx + yy) / 2], -1)
    return np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("toy")
    subprocess.run([sys.executable, str(ROOT / "scripts/toy_object.py"), "--out", str(out),
                    "--objects", "2", "--level", "1", "--inplane-steps", "12", "--frames", "1"],
                   check=True, capture_output=True)
    bank = out / "bank.h5"
    with Bank(bank) as b:  # object 1, a view of the level-1 sphere turned by 0 deg
        row = b.rows_of(1).start + 24
        rgb, mask = b.read("rgb", row), b.read("mask", row)
    rgb = cv2.resize(rgb, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_AREA)
    mask = cv2.resize(mask * 255, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_LINEAR) > 127
    photo = _background(np.random.default_rng(0))
    y0, x0 = 150, 260
    h, w = mask.shape
    patch = photo[y0:y0 + h, x0:x0 + w]
    patch[mask] = rgb[mask]
    ys, xs = np.nonzero(mask)
    box = (x0 + xs.min(), y0 + ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
    Image.fromarray(photo).save(out / "photo.png")
    Image.fromarray(_background(np.random.default_rng(1))).save(out / "empty.png")
    return {"dir": out, "bank": bank, "photo": out / "photo.png", "box": box,
            "empty": out / "empty.png"}


def _detect(scene, out, *extra):
    return detect_main(["--bank", str(scene["bank"]), "--K", K_TEXT, "--distance-mm", DISTANCE,
                        "--out", str(out), "--quiet", *extra])


def test_detect_finds_the_object_at_its_box(scene, tmp_path):
    assert _detect(scene, tmp_path / "det", "--image", str(scene["photo"])) == 0
    dets = json.loads((tmp_path / "det" / "detections.json").read_text())
    assert dets, "no detection"
    best = {}
    for d in dets:  # best first per object
        best.setdefault(d["category_id"], d)
    assert iou(best[1]["bbox"], scene["box"]) >= 0.5, (best, scene["box"])
    assert best[1]["score"] > best.get(2, {"score": 0.0})["score"]
    assert all(set(d) == {"scene_id", "image_id", "category_id", "bbox", "score", "time"}
               for d in dets)
    assert (tmp_path / "det" / "overlays" / "000000_000000.png").is_file()


def test_predict_without_a_box_detects_then_poses(scene, tmp_path):
    out = tmp_path / "pred"
    assert predict_main(["--bank", str(scene["bank"]), "--image", str(scene["photo"]), "--K",
                         K_TEXT, "--distance-mm", DISTANCE, "--obj-id", "1", "--no-refine",
                         "--out", str(out), "--quiet"]) == 0
    poses = json.loads((out / "poses.json").read_text())
    top = [p for p in poses if p["rank"] == 0]
    assert top and top[0]["obj_id"] == 1
    assert iou(top[0]["det_bbox"], scene["box"]) >= 0.5
    # the distance of the pasted view: 400 mm templates seen at scale 0.8 (f 572 vs 448 px)
    assert top[0]["t_m2c_mm"][2] == pytest.approx(400 / SCALE * 572.4 / 448, rel=0.15)
    assert json.loads((out / "timing.json").read_text())["detected"] is True


def test_a_photo_without_the_object_is_an_empty_result(scene, tmp_path, capsys):
    out = tmp_path / "none"
    assert _detect(scene, out, "--image", str(scene["empty"]), "--det-threshold", "0.9") == 0
    assert json.loads((out / "detections.json").read_text()) == []
    assert "no detection above the threshold" in capsys.readouterr().out


@pytest.mark.parametrize("args, message", [
    (["--K", "572,573,1300,900"], "principal point"),
    (["--obj-id", "7"], "--obj-id [7]: not in the banks"),
    (["--distance-mm", "900,400"], "--distance-mm"),
    (["--det-threshold", "1.5"], "--det-threshold"),
])
def test_bad_input_exits_2_naming_it(scene, tmp_path, capsys, args, message):
    out = tmp_path / "bad"
    argv = ["--bank", str(scene["bank"]), "--image", str(scene["photo"]), "--K", K_TEXT,
            "--out", str(out), "--quiet"]
    for i in range(0, len(args), 2):  # replace or add each option
        if args[i] in argv:
            argv[argv.index(args[i]) + 1] = args[i + 1]
        else:
            argv += args[i:i + 2]
    assert detect_main(argv) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_a_bank_with_empty_masks_is_refused(scene, tmp_path, capsys):
    import shutil

    import h5py

    bad = tmp_path / "nomask.h5"
    shutil.copy(scene["bank"], bad)
    with h5py.File(bad, "r+") as f:
        f["templates/mask"][...] = 0
    assert detect_main(["--bank", str(bad), "--image", str(scene["photo"]), "--K", K_TEXT,
                        "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "masks are empty" in capsys.readouterr().err


def test_line2d_templates_are_built_once_then_read_back(scene, tmp_path):
    from matcher.detection.detector import DEFAULTS
    from matcher.detection.line2d import Line2DTemplates, cache_folder

    cfg = {**DEFAULTS, "distance_mm": [450.0, 900.0]}
    built = Line2DTemplates(scene["bank"], 1, 572.4, cfg, tmp_path)
    folder = cache_folder(scene["bank"], 1, 572.4, cfg, tmp_path)
    assert (folder / "meta.npz").is_file() and (folder / "class_1.yml.gz").is_file()
    read = Line2DTemplates(scene["bank"], 1, 572.4, cfg, tmp_path)
    assert len(read) == len(built) > 100
    # read once: every template's points are rows of one array (not a copy of it each)
    assert len({id(m[4].base) for m in read.meta.values()}) == 1
    photo = np.asarray(Image.open(scene["photo"]))
    a, b = built.match(photo, 80.0), read.match(photo, 80.0)
    assert [(p.box, p.similarity, p.bank_row) for p in a[:50]] == \
        [(p.box, p.similarity, p.bank_row) for p in b[:50]]
    # another focal length or distance range is another set of templates
    assert cache_folder(scene["bank"], 1, 600.0, cfg, tmp_path) != folder
    assert cache_folder(scene["bank"], 1, 572.4, {**cfg, "distance_mm": [300.0, 900.0]},
                        tmp_path) != folder


def test_without_cv2_linemod_the_command_names_the_package(scene, tmp_path, capsys,
                                                           monkeypatch):
    import types

    monkeypatch.setitem(sys.modules, "cv2", types.SimpleNamespace(__version__="4.10.0"))
    out = tmp_path / "o"
    assert _detect(scene, out, "--image", str(scene["photo"])) == 2
    assert "opencv-contrib-python-headless==4.10.0.84" in capsys.readouterr().err
    assert not out.exists()


def test_features_of_many_crops_equal_one_by_one(scene):
    from matcher.data.bbox_banks import bbox_bank
    from matcher.engine.estimator import PoseEstimator

    est = PoseEstimator("pretrained", [bbox_bank(scene["bank"], 224, progress=False)])
    crops = np.stack([np.asarray(Image.open(scene["photo"]))[i:i + 224, j:j + 224]
                      for i, j in ((0, 0), (100, 200), (250, 400))])
    many = est.features_many(crops)
    one = np.stack([est.features(c) for c in crops])
    assert many.shape == one.shape == (3, 1, *one.shape[2:])
    assert np.abs(many - one).max() <= 1e-4 * np.abs(one).max()


def test_detect_is_the_selection_of_its_candidates(scene):
    from matcher.data.bbox_banks import bbox_bank
    from matcher.detection.detector import Detector
    from matcher.engine.estimator import PoseEstimator

    est = PoseEstimator("pretrained", [bbox_bank(scene["bank"], 224, progress=False)])
    det = Detector(est, [scene["bank"]], config={"distance_mm": [450.0, 900.0]})
    rgb = np.asarray(Image.open(scene["photo"]).convert("RGB"))
    K = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]])
    cands = det.candidates(rgb, K)
    assert {d.obj_id for d in cands} == {1, 2}
    assert all(sum(d.obj_id == o for d in cands) <= det.cfg["proposals"] for o in (1, 2))
    found = det.select(cands)
    assert [d.bbox for d in found] == [d.bbox for d in det.detect(rgb, K)]
    assert all(d.score >= det.cfg["score_threshold"] for d in found)
    assert {id(d) for d in found} <= {id(d) for d in cands}
    best = max((d for d in cands if d.obj_id == 1), key=lambda d: d.score)
    assert iou(best.bbox, scene["box"]) >= 0.5
