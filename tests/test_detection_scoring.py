"""benchmarks/detection_scoring.py: recall, AP50 and false positives against whole-object and
visible boxes, on hand-made rows with known answers."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from detection_scoring import average_precision, match, score  # noqa: E402

# object 1 is half hidden: its whole box is (0, 0, 100, 100), its visible part the left half
GTS = [[1, [0, 0, 100, 100], [0, 0, 50, 100], 0.5], [2, [200, 0, 50, 50], [200, 0, 50, 50], 0.2]]


def _det(obj, box, s):
    return {"obj_id": obj, "bbox": box, "score": s}


def test_the_box_kind_decides_which_detection_is_right():
    whole, half = _det(1, [0, 0, 100, 100], 0.9), _det(1, [0, 0, 50, 100], 0.8)
    rows = [{"gts": GTS, "detections": [whole, half]}]
    flags, rank = match(rows[0]["detections"], GTS, 0.3, "bbox_obj")
    assert [f for _, f in flags] == [1, 0] and rank == {0: 0}
    flags, rank = match(rows[0]["detections"], GTS, 0.3, "bbox_visib")
    assert [f for _, f in flags] == [1, 0] and rank == {0: 0}  # IoU 0.5 with the half: still
    assert score(rows, 0.3, "bbox_obj")["total"]["recall_top1"] == 1.0
    rows = [{"gts": GTS, "detections": [half, whole]}]  # the half box first
    assert score(rows, 0.3, "bbox_obj")["objects"][1]["recall_top1"] == 1.0  # IoU 0.5 >= 0.5
    rows = [{"gts": GTS, "detections": [_det(1, [0, 0, 40, 100], 0.9)]}]
    assert score(rows, 0.3, "bbox_obj")["total"]["recall_top1"] == 0.0  # IoU 0.4
    assert score(rows, 0.3, "bbox_visib")["total"]["recall_top1"] == 1.0  # IoU 0.8


def test_an_under_visible_ground_truth_is_neither_counted_nor_a_false_positive():
    rows = [{"gts": GTS, "detections": [_det(2, [200, 0, 50, 50], 0.7),
                                        _det(2, [400, 0, 50, 50], 0.6)]}]
    s = score(rows, 0.3, "bbox_obj")
    assert s["objects"][2]["ground_truths"] == 0
    assert s["objects"][2]["fp_per_image"] == 1.0  # the second box only
    assert s["total"]["ground_truths"] == 1


def test_average_precision_known_answers():
    assert average_precision([0.9, 0.8], [1, 1], 2) == pytest.approx(1.0)
    assert average_precision([0.9, 0.8], [0, 1], 1) == pytest.approx(0.5)
    assert average_precision([0.9, 0.8, 0.7], [1, 0, 1], 2) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert average_precision([0.9], [1], 4) == pytest.approx(0.25)
