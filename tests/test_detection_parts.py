"""The parts of matcher.detection without a network: boxes and NMS (known answers and
properties), LINE-2D's scales, BOP detections read
back, and the error that names the OpenCV package."""

import json
import sys
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from matcher.detection.bop_detections import Detection, load_detections, save_detections
from matcher.detection.boxes import iou, iou_matrix, nms
from matcher.detection.line2d import scales_for


# ------------------------------------------------------------------ boxes
def test_iou_known_answers():
    assert iou((0, 0, 10, 10), (0, 0, 10, 10)) == 1.0
    assert iou((0, 0, 10, 10), (5, 0, 10, 10)) == pytest.approx(50 / 150)
    assert iou((0, 0, 10, 10), (10, 0, 10, 10)) == 0.0  # touching edges share no pixel
    assert iou((0, 0, 0, 10), (0, 0, 0, 10)) == 0.0  # no area


box = st.tuples(st.floats(0, 500), st.floats(0, 400), st.floats(1, 200), st.floats(1, 200))


@settings(max_examples=60, deadline=None)
@given(st.lists(box, min_size=1, max_size=30), st.floats(0.1, 0.9))
def test_nms_keeps_no_overlapping_pair_and_drops_only_overlapped_boxes(boxes, thr):
    b = np.array(boxes)
    scores = np.arange(len(b))[::-1].astype(float)  # distinct, best first
    keep = nms(b, scores, thr)
    m = iou_matrix(b, b)
    assert np.allclose(np.diag(m), 1.0)
    for i in keep:
        for j in keep:
            assert i == j or m[i, j] <= thr + 1e-12
    for j in set(range(len(b))) - set(keep.tolist()):
        assert any(m[i, j] > thr and scores[i] > scores[j] for i in keep)
    assert list(nms(b, scores, thr, limit=1)) == [0]


def test_iou_matrix_matches_iou():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 100, (5, 4)) + [0, 0, 1, 1]
    b = rng.uniform(0, 100, (7, 4)) + [0, 0, 1, 1]
    m = iou_matrix(a, b)
    assert m.shape == (5, 7)
    assert np.allclose(m, [[iou(x, y) for y in b] for x in a])


# ------------------------------------------------------------------ LINE-2D geometry
def test_scales_cover_the_distance_range_in_steps():
    # LINEMOD's camera (f 572.4 px) against 400 mm templates of f 448 px
    s = scales_for(572.4, 448.0, 400.0, (350.0, 650.0), 1.2)
    assert s[0] == pytest.approx(572.4 / 448 * 400 / 650)
    assert s[-1] == pytest.approx(572.4 / 448 * 400 / 350)
    ratios = np.array(s[1:]) / np.array(s[:-1])
    assert np.all(ratios <= 1.2 + 1e-9) and np.allclose(ratios, ratios[0])
    assert len(scales_for(572.4, 448.0, 400.0, (500.0, 500.0), 1.2)) == 1
    with pytest.raises(ValueError, match="distance_mm"):
        scales_for(572.4, 448.0, 400.0, (600.0, 300.0), 1.2)
    with pytest.raises(ValueError, match="scale_step"):
        scales_for(572.4, 448.0, 400.0, (300.0, 600.0), 1.0)


def test_without_the_contrib_build_the_package_is_named(monkeypatch):
    from matcher.detection import line2d

    monkeypatch.setitem(sys.modules, "cv2", types.SimpleNamespace(__version__="4.10.0"))
    with pytest.raises(ImportError, match="opencv-contrib-python-headless==4.10.0.84"):
        line2d.linemod()


# ------------------------------------------------------------------ BOP detections
def test_detections_read_back(tmp_path):
    dets = [Detection(2, 3, 5, (376.0, 226.0, 60.0, 91.0), 0.75, 1.5),
            Detection(2, 3, 6, (346.5, 73.0, 65.0, 50.0), 0.5, 1.5)]
    path = tmp_path / "dets.json"
    save_detections(path, dets)
    entries = json.loads(path.read_text())
    assert entries[0] == {"scene_id": 2, "image_id": 3, "category_id": 5,
                          "bbox": [376.0, 226.0, 60.0, 91.0], "score": 0.75, "time": 1.5}
    assert load_detections(path) == dets
    save_detections(path, [])
    assert load_detections(path) == []


def test_malformed_detections_name_the_entry(tmp_path):
    path = tmp_path / "dets.json"
    path.write_text(json.dumps([{"scene_id": 1, "image_id": 0, "category_id": 1,
                                 "bbox": [1, 2, 3, 4]}, {"scene_id": 1, "image_id": 0}]))
    with pytest.raises(ValueError, match=r"entry 1 lacks \['category_id', 'bbox'\]"):
        load_detections(path)
