"""matcher.predict on real photographs from their 2D boxes alone: a Blender bank of
the bop_mini cat, the shipped model, the three LINEMOD cat frames through ``--bop`` with BOP
detections made of the frames' ``bbox_obj``; the results read back and scored against the GT."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("bpy")
pytest.importorskip("torch")
pytest.importorskip("efficientnet_lite_pytorch")

from conftest import SHARED  # noqa: E402

from matcher.prediction.cli import main  # noqa: E402
from matcher.prediction.results import load_results_csv  # noqa: E402
from posekit.geometry.pose_error import viewpoint_error_deg  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.render]
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def predicted(tmp_path_factory):
    lm = SHARED / "data" / "bop_mini" / "lm"
    if not lm.is_dir():
        pytest.skip(f"{lm} not present (reference data of the project's team)")
    d = tmp_path_factory.mktemp("predict_real")
    bank = d / "cat.h5"
    subprocess.run([sys.executable, "scripts/render.py", "--models", str(lm / "models"),
                    "--obj-ids", "6", "--preset", "custom", "--level", "2", "--hemisphere",
                    "upper", "--inplane-steps", "12", "--size", "224", "--quiet", "--out",
                    str(bank)], check=True, cwd=ROOT)
    scene = lm / "test" / "000006"
    gt = json.loads((scene / "scene_gt.json").read_text())
    info = json.loads((scene / "scene_gt_info.json").read_text())
    dets = [{"scene_id": 6, "image_id": int(k), "category_id": 6, "bbox": info[k][0]["bbox_obj"],
             "score": 1.0, "time": 0.0} for k in sorted(gt, key=int)]
    (d / "dets.json").write_text(json.dumps(dets))
    out = d / "pred"
    assert main(["--bank", str(bank), "--bop", str(lm / "test"), "--detections",
                 str(d / "dets.json"), "--out", str(out), "--quiet"]) == 0
    return out, gt


def test_real_cat_frames_from_boxes(predicted):
    out, gt = predicted
    rows = load_results_csv(out / "results.csv")
    assert [(r.scene_id, r.im_id, r.obj_id) for r in rows] == [(6, 0, 6), (6, 32, 6), (6, 500, 6)]
    errors = []
    for r in rows:
        g = gt[str(r.im_id)][0]
        R_gt, t_gt = np.reshape(g["cam_R_m2c"], (3, 3)), np.array(g["cam_t_m2c"])
        assert np.linalg.norm(r.t_m2c - t_gt) < 0.06 * t_gt[2]  # projective distance: < 6 %
        errors.append(float(viewpoint_error_deg(r.R_m2c, r.t_m2c, R_gt, t_gt)))
    # measured 9.7, 20.2, 5.7 deg (71 views x 12 in-plane angles; benchmarks/predict.py has the
    # finer bank): two of three within Acc15's 15 deg, none beyond 30
    assert sorted(errors)[1] < 15 and max(errors) < 30, errors
    assert len(list((out / "overlays").glob("*.png"))) == 3


def test_results_read_as_bop_toolkit_reads_them(predicted):
    """An independent reader with bop_toolkit's rules (inout.load_bop_results and
    check_consistent_timings): header line, 7 comma-separated fields, R 3x3 and t 3x1 from
    space-separated numbers, one time per image."""
    out, gt = predicted
    lines = (out / "results.csv").read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    times = {}
    for line in lines[1:]:
        elems = line.split(",")
        assert len(elems) == 7
        R = np.array(list(map(float, elems[4].split())), np.float64).reshape((3, 3))
        t = np.array(list(map(float, elems[5].split())), np.float64).reshape((3, 1))
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and t[2, 0] > 0
        key = (int(elems[0]), int(elems[1]))
        times.setdefault(key, float(elems[6]))
        assert abs(times[key] - float(elems[6])) <= 0.001 and times[key] > 0
    assert sorted(times) == [(6, int(k)) for k in sorted(gt, key=int)]
