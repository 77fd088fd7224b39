"""matcher.predict: poses from 2D boxes. Geometry against known answers (rasterised
silhouettes of a mesh seen off-axis), the command on real HDF5 banks and a real (untrained)
network, the BOP results format read back by an independent parser, and the bad inputs."""

import csv
import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("cv2")

import bopgen  # noqa: E402
import trainbanks  # noqa: E402

from matcher.data.raster import render_silhouette  # noqa: E402
from matcher.engine.pose import bbox_of_mask  # noqa: E402
from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.nets.models import build_model  # noqa: E402
from matcher.prediction.cli import main  # noqa: E402
from matcher.prediction.inputs import PredictError, parse_K, read_detections  # noqa: E402
from matcher.prediction.predictor import pose_from_template  # noqa: E402
from matcher.prediction.results import ResultRow, load_results_csv, save_results_csv  # noqa: E402
from posekit.geometry.crops import mask_box, ray_rotation, template_K, virtual_box_crop  # noqa: E402
from posekit.geometry.poses import look_at  # noqa: E402
from template_bank import Bank  # noqa: E402

K_LM = np.array(bopgen.K_LM).reshape(3, 3)


def _rot(axis, deg):
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    x, y, z = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.array([[c + x * x * (1 - c), x * y * (1 - c) - z * s, x * z * (1 - c) + y * s],
                     [y * x * (1 - c) + z * s, c + y * y * (1 - c), y * z * (1 - c) - x * s],
                     [z * x * (1 - c) - y * s, z * y * (1 - c) + x * s, c + z * z * (1 - c)]])


def _angle_deg(R1, R2):
    return math.degrees(math.acos(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1)))


def _box_mesh(sx=80.0, sy=50.0, sz=30.0):
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)]) / 2
    f = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
         [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    return v, np.array(f)


# ------------------------------------------------------------------ geometry
@pytest.mark.parametrize("t", [(0, 0, 5), (120, -80, 900), (-300, 200, 700)])
def test_ray_rotation_is_the_virtual_crop_rotation_and_maps_the_ray_to_z(t):
    R = ray_rotation(t)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1)
    assert np.allclose(R @ (np.array(t) / np.linalg.norm(t)), [0, 0, 1], atol=1e-12)
    crop = virtual_box_crop(K_LM, np.eye(3), t, 64, align_up=False)
    assert np.allclose(R, crop.R_c2v, atol=1e-12)


def test_ray_rotation_refuses_the_origin():
    with pytest.raises(ValueError, match="non-zero"):
        ray_rotation([0, 0, 0])


@pytest.mark.parametrize("cam_axis, cam_deg", [((0, 1, 0), 14.0), ((1, 0.5, 0), -12.0)])
def test_pose_from_an_on_axis_template_of_an_off_axis_object(cam_axis, cam_deg):
    """Known answer: the photo's camera is the template's camera turned by ``cam_deg`` (a pure
    rotation, so the true pose is exact), the object 2.5x farther. The box-crop correction
    recovers the rotation within 1.5 deg; without it the error is about the turn."""
    v, f = _box_mesh()
    R_tpl = look_at(np.array([0.3, -0.5, 0.8]) * 400 / np.linalg.norm([0.3, -0.5, 0.8]))[0]
    t_tpl = np.array([0.0, 0.0, 400.0])
    K_tpl = template_K(224)
    sil_t = render_silhouette(v, f, K_tpl, R_tpl, t_tpl, (224, 224))
    R_cam = _rot(cam_axis, cam_deg)
    R_true, t_true = R_cam @ R_tpl, R_cam @ (t_tpl * 2.5)
    sil_q = render_silhouette(v, f, K_LM, R_true, t_true, (480, 640))
    R, t = pose_from_template(R_tpl, t_tpl, K_tpl, bbox_of_mask(sil_t), K_LM, mask_box(sil_q))
    assert _angle_deg(R, R_true) < 1.5
    assert _angle_deg(R_tpl, R_true) > abs(cam_deg) * 0.7  # what the correction removes
    assert np.linalg.norm(t - t_true) < 0.03 * np.linalg.norm(t_true)


def test_pose_from_template_is_exact_on_axis():
    v, f = _box_mesh()
    R_tpl = _rot((1, 2, 3), 40.0)
    t_tpl, K = np.array([0.0, 0.0, 400.0]), template_K(128)
    box = bbox_of_mask(render_silhouette(v, f, K, R_tpl, t_tpl, (128, 128)))
    R, t = pose_from_template(R_tpl, t_tpl, K, box, K, mask_box(
        render_silhouette(v, f, K, R_tpl, t_tpl, (128, 128))))
    assert np.allclose(R, R_tpl, atol=1e-9) and np.allclose(t, t_tpl, atol=1e-6)


# ------------------------------------------------------------------ inputs and formats
@pytest.mark.parametrize("text", ["1,2,3", "a,b,c,d", "1,2,3,4,5", "0,500,320,240", "1,2,nan,4"])
def test_K_must_be_four_numbers(text):
    with pytest.raises(PredictError, match="--K"):
        parse_K(text)


def test_results_csv_is_bop_format_read_back_independently(tmp_path):
    rows = [ResultRow(2, 3, 5, 0.75, _rot((0, 0, 1), 30), np.array([10.0, -20.5, 1000.0]), 0.5),
            ResultRow(2, 3, 6, 0.5, np.eye(3), np.array([1.0, 2.0, 3.0]), 0.5)]
    path = tmp_path / "results.csv"
    save_results_csv(path, rows)
    with open(path, newline="") as fh:  # the independent reader: csv + split, as bop_toolkit
        table = list(csv.reader(fh))
    assert table[0] == ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
    assert len(table) == 3 and all(len(r) == 7 for r in table)
    R = np.array([float(x) for x in table[1][4].split(" ")]).reshape(3, 3)
    assert np.allclose(R, rows[0].R_m2c, atol=1e-8)
    assert [float(x) for x in table[1][5].split(" ")] == [10.0, -20.5, 1000.0]
    assert (int(table[2][2]), float(table[2][3]), float(table[2][6])) == (6, 0.5, 0.5)
    back = load_results_csv(path)  # and the paired reader
    assert [r.obj_id for r in back] == [5, 6] and np.allclose(back[0].t_m2c, rows[0].t_m2c)


def test_detections_of_another_format_are_refused(tmp_path):
    bad = {"dict.json": {"scene_id": 1}, "keys.json": [{"scene_id": 1, "image_id": 0}],
           "box.json": [{"scene_id": 1, "image_id": 0, "category_id": 1, "bbox": [1, 2, 3]}],
           "csv.json": None}
    for name, data in bad.items():
        p = tmp_path / name
        p.write_text("scene_id,im_id\n1,2\n" if data is None else json.dumps(data))
        with pytest.raises(PredictError, match=name):
            read_detections(p)


# ------------------------------------------------------------------ the command
@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A 32 px bank of textured spheres (3 objects), an untrained base network, and a BOP
    folder whose one photo (160 x 120) holds template 17 of object 2 pasted at (70, 40), with
    the principal point moved along: that template is then the exact answer."""
    d = tmp_path_factory.mktemp("predict")
    bank = trainbanks.write(d / "t.h5", (1, 2, 3), 32, level=2)
    torch.manual_seed(0)
    run = d / "run"
    ckpt.save(run, build_model("base", input_size=32, feature_dim=8),
              {"banks": {}, "step": 0, "epoch": 0})
    with Bank(bank) as b:
        row = int(np.flatnonzero(b.read("obj_id") == 2)[17])
        rgb, mask, K = b.read("rgb", row), b.read("mask", row), b.read("K", row)
        R, t = b.read("R_m2c", row), b.read("t_m2c", row)
    photo = np.zeros((120, 160, 3), np.uint8)
    photo[40:72, 70:102] = rgb
    K_photo = K.copy()
    K_photo[0, 2] += 70
    K_photo[1, 2] += 40
    box = mask_box(mask) + [70, 40, 0, 0]
    split = d / "bop" / "test"
    bopgen.write_scene(split, 1, {0: [bopgen.gt_entry(2, R, t)]}, K=K_photo.ravel().tolist())
    bopgen.write_png(split / "000001" / "rgb" / "000000.png", photo)
    dets = d / "dets.json"
    dets.write_text(json.dumps([{"scene_id": 1, "image_id": 0, "category_id": 2,
                                 "bbox": box.tolist(), "score": 0.9, "time": 0.25}]))
    return {"bank": str(bank), "run": str(run), "split": split, "dets": dets, "box": box,
            "K": K_photo, "R": R, "t": t, "row": row, "photo": split / "000001" / "rgb" /
            "000000.png", "dir": d}


def _single(s, out, *extra):
    K = s["K"]
    return ["--checkpoint", s["run"], "--bank", s["bank"], "--image", str(s["photo"]), "--K",
            f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}", "--box",
            ",".join(str(v) for v in s["box"]), "--out", str(out), "--quiet", *extra]


def test_one_image_finds_the_pasted_template_and_its_pose(setup, tmp_path):
    out = tmp_path / "pred"
    assert main(_single(setup, out, "--topk", "3", "--cache-dir", str(tmp_path),
                        "--no-refine")) == 0  # the coarse pose: the template's, exactly
    poses = json.loads((out / "poses.json").read_text())
    assert len(poses) == 3 and [p["rank"] for p in poses] == [0, 1, 2]
    top = poses[0]
    assert top["obj_id"] == 2 and top["template_row"] == setup["row"]
    assert np.allclose(top["R_m2c"], setup["R"], atol=1e-6)
    assert np.allclose(top["t_m2c_mm"], setup["t"], atol=1e-3)  # same box, same focal length
    assert set(top["timing_s"]) == {"crop_s", "network_s", "search_s", "pose_s"}
    rows = load_results_csv(out / "results.csv")
    assert len(rows) == 3 and rows[0].score >= rows[1].score >= rows[2].score
    from PIL import Image

    size = Image.open(out / "overlays" / "000000_000000.png").size
    assert size == (160 + 256, 128)  # photo + 2 tiles; one detection: one tile row
    assert sorted(p.name for p in tmp_path.glob("*.h5")) == ["t.bbox32s1.h5"]  # the cache
    assert not (tmp_path / "pred.partial").exists()


def test_delta_sets_the_scores_and_a_bad_one_is_refused(setup, tmp_path, capsys):
    scores = {}
    for delta in ("0", "0.95"):
        out = tmp_path / f"pred{delta}"
        assert main(_single(setup, out, "--topk", "3", "--cache-dir", str(tmp_path),
                            "--no-refine", "--no-overlays", "--delta", delta)) == 0
        scores[delta] = [r.score for r in load_results_csv(out / "results.csv")]
        timing = json.loads((out / "timing.json").read_text())
        assert timing["scoring"] == {"delta": float(delta), "use_mask": True,
                                     "use_occlusion": True}
    # fewer cells count at the higher threshold: every k-th best score is lower or equal
    assert all(a >= b - 1e-6 for a, b in zip(scores["0"], scores["0.95"], strict=True))
    assert scores["0"] != scores["0.95"]
    for bad in ("-0.1", "1.5", "nan"):
        out = tmp_path / "bad"
        assert main(_single(setup, out, "--delta", bad, "--cache-dir", str(tmp_path))) == 2
        err = capsys.readouterr().err
        assert f"--delta {float(bad)}: Sim*'s occlusion threshold is a cosine in [0, 1)" in err
        assert not out.exists()


def test_refined_by_default_and_said_so(setup, tmp_path):
    out = tmp_path / "pred"
    assert main(_single(setup, out, "--cache-dir", str(tmp_path), "--no-overlays")) == 0
    top = json.loads((out / "poses.json").read_text())[0]
    assert set(top["timing_s"]) == {"crop_s", "network_s", "search_s", "pose_s", "refine_s"}
    timing = json.loads((out / "timing.json").read_text())
    assert timing["refined"] is True
    assert timing["refine_fallbacks"] == (0 if top["refined"] else 1)
    if top["refined"]:  # PnP from the pasted template's own 3D points: near its pose
        assert top["refine_inliers"] >= 12 and _angle_deg(np.array(top["R_m2c"]),
                                                          setup["R"]) < 10


def test_bop_folder_and_detections_write_bop_results(setup, tmp_path):
    out = tmp_path / "bop"
    argv = ["--checkpoint", setup["run"], "--bank", setup["bank"], "--bop", str(setup["split"]),
            "--detections", str(setup["dets"]), "--out", str(out), "--quiet", "--cache-dir",
            str(tmp_path)]
    assert main(argv) == 0
    rows = load_results_csv(out / "results.csv")
    assert [(r.scene_id, r.im_id, r.obj_id) for r in rows] == [(1, 0, 2)]
    assert rows[0].time_s > 0.25  # ours plus the detector's
    assert _angle_deg(rows[0].R_m2c, setup["R"]) < 0.01  # 9 digits in the file
    timing = json.loads((out / "timing.json").read_text())
    assert timing["detections"] == 1 and timing["total_median_s"] > 0
    assert main(argv) == 2  # a previous prediction: --overwrite needed
    assert main([*argv, "--overwrite"]) == 0


def _bad(setup, tmp_path, capsys, argv, needle):
    out = tmp_path / "bad"
    assert main(argv(out)) == 2
    err = capsys.readouterr().err
    assert needle in err, err
    assert not out.exists() and not (tmp_path / "bad.partial").exists()


@pytest.mark.parametrize("change, needle", [
    (("--image", "nope.png"), "nope.png"),
    (("--K", "1,2,3"), "--K"),
    (("--box", "10,10,0,5"), "zero size"),
    (("--box", "150,100,40,40"), "outside the 160x120 image"),
    (("--obj-id", "9"), "--obj-id 9"),
])
def test_bad_single_image_input_exits_2_and_writes_nothing(setup, tmp_path, capsys, change,
                                                           needle):
    def argv(out):
        a = _single(setup, out)
        if change[0] in a:
            a[a.index(change[0]) + 1] = change[1]
        else:
            a += list(change)
        return a
    _bad(setup, tmp_path, capsys, argv, needle)


def test_detections_of_an_unknown_object_or_format_exit_2(setup, tmp_path, capsys):
    for data, needle in (([{"scene_id": 1, "image_id": 0, "category_id": 7, "bbox": [1, 1, 5, 5],
                            "score": 1, "time": 0}], "category_id 7"),
                         ({"results": []}, "expected a JSON list"),
                         ([{"scene_id": 1, "image_id": 5, "category_id": 2, "bbox": [1, 1, 5, 5],
                            "score": 1, "time": 0}], "no rgb image 5 in scene 1"),
                         ([{"scene_id": 1, "image_id": 0, "category_id": 2, "bbox": [1, 1, 0, 5],
                            "score": 1, "time": 0}], "zero size")):
        dets = tmp_path / "d.json"
        dets.write_text(json.dumps(data))
        _bad(setup, tmp_path, capsys, lambda out, dets=dets: [
            "--checkpoint", setup["run"], "--bank", setup["bank"], "--bop", str(setup["split"]),
            "--detections", str(dets), "--out", str(out), "--quiet"], needle)


def test_precision_of_a_first_indexing_is_recorded(setup, tmp_path):
    out = tmp_path / "bf16"
    assert main(_single(setup, out, "--cache-dir", str(tmp_path), "--precision",
                        "bfloat16")) == 0
    with Bank(tmp_path / "t.bbox32s1.h5") as b:
        assert b.features.extractor == "base+bf16"
    top = json.loads((out / "poses.json").read_text())[0]
    assert top["template_row"] == setup["row"]  # bf16 templates still find the pasted one


@pytest.mark.parametrize("case", ["empty list", "all below --min-score"])
def test_no_detection_left_is_an_empty_result_not_an_error(setup, tmp_path, capsys, case):
    dets = tmp_path / "d.json"
    dets.write_text("[]" if case == "empty list" else setup["dets"].read_text())
    before = dets.read_bytes()
    out = tmp_path / "none"
    argv = ["--checkpoint", setup["run"], "--bank", setup["bank"], "--bop", str(setup["split"]),
            "--detections", str(dets), "--out", str(out), "--quiet", "--cache-dir",
            str(tmp_path), "--min-score", "0" if case == "empty list" else "0.95"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert f"{dets}: no detection with score >= --min-score" in err and "Traceback" not in err
    assert load_results_csv(out / "results.csv") == []
    assert json.loads((out / "poses.json").read_text()) == []
    assert json.loads((out / "timing.json").read_text())["detections"] == 0
    assert not (tmp_path / "none.partial").exists() and dets.read_bytes() == before


def test_an_all_zero_camera_is_refused_before_any_work(setup, tmp_path, capsys):
    import shutil

    split = tmp_path / "test"
    shutil.copytree(setup["split"], split)
    cams = split / "000001" / "scene_camera.json"
    cams.write_text(json.dumps({"0": {"cam_K": [0.0] * 9, "depth_scale": 1.0}}))
    before = cams.read_bytes()
    _bad(setup, tmp_path, capsys, lambda out: [
        "--checkpoint", setup["run"], "--bank", setup["bank"], "--bop", str(split),
        "--detections", str(setup["dets"]), "--out", str(out), "--quiet"],
        f"{cams}: image 0: cam_K [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0] is not a pinhole")
    assert cams.read_bytes() == before


def test_a_bank_smaller_than_the_model_is_refused_unless_resize(setup, tmp_path, capsys):
    small = trainbanks.write(tmp_path / "small.h5", (2,), 16, level=1)
    before = small.read_bytes()

    def argv(out, *extra):
        a = _single(setup, out, "--cache-dir", str(tmp_path), *extra)
        a[a.index("--bank") + 1] = str(small)
        return a

    _bad(setup, tmp_path, capsys, argv, f"--bank {small}: images are 16x16 but the model "
                                        f"takes 32x32")
    assert small.read_bytes() == before and not list(tmp_path.glob("small.bbox*"))
    assert main(argv(tmp_path / "p", "--resize")) == 0
    assert f"warning: --bank {small}: 16 px templates enlarged to the model's 32 px" in \
        capsys.readouterr().err
