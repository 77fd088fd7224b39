"""Acc15 / recognition / symmetric handling against hand-computed cases; projective distance."""

import numpy as np
import pytest

from matcher.engine.pose import bbox_of_mask, projective_translation
from matcher.evaluation.metrics import query_errors, summarize


def _dir(deg_from_z, az=0.0):
    a, b = np.radians(deg_from_z), np.radians(az)
    return np.array([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)])


def test_acc15_hand_computed():
    gt = np.stack([_dir(30)] * 4)
    pred = np.stack([_dir(40), _dir(46), _dir(30), _dir(30, 180)])
    e = query_errors([1, 1, 2, 1], pred, [1, 1, 1, 1], gt, {})
    np.testing.assert_allclose(e["pose_error_deg"], [10, 16, 0, 60], atol=1e-9)
    assert e["acc15"].tolist() == [True, False, False, False]  # 3rd: right pose, wrong object
    s = summarize(e, [1, 1, 1, 1])
    assert s["acc15"] == 0.25 and s["recognition"]["overall"] == 0.75
    assert s["mean_pose_error_deg"] == pytest.approx(86 / 4)
    assert s["mean_pose_error_deg_correct_object"] == pytest.approx(86 / 3)
    assert s["per_object"]["1"]["queries"] == 4


def test_symmetric_object_scored_correctly():
    # Continuous symmetry about z: any azimuth is the same view; a discrete 180 deg about x
    # maps +z views to -z views.
    cont = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    flip = {"symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]]}
    gt = np.stack([_dir(30), _dir(20)])
    pred = np.stack([_dir(30, 170), _dir(180 - 20)])
    e = query_errors([5, 7], pred, [5, 7], gt, {5: cont, 7: flip})
    np.testing.assert_allclose(e["pose_error_deg"], [0, 0], atol=1e-6)
    e_plain = query_errors([5, 7], pred, [5, 7], gt, {})
    # without symmetries: acos(cos^2 30 + sin^2 30 cos 170) and 160 - 20
    expect = np.degrees(np.arccos(0.75 + 0.25 * np.cos(np.radians(170))))
    np.testing.assert_allclose(e_plain["pose_error_deg"], [expect, 140], atol=1e-6)


def test_per_object_recognition():
    gt_obj = [1, 1, 2, 2, 2]
    d = np.stack([_dir(10)] * 5)
    e = query_errors([1, 2, 2, 2, 1], d, gt_obj, d, {})
    s = summarize(e, gt_obj)
    assert s["recognition"]["per_object"] == {"1": 0.5, "2": pytest.approx(2 / 3)}
    assert s["per_object"]["2"]["acc15"] == pytest.approx(2 / 3)


def test_shape_errors():
    with pytest.raises(ValueError, match="viewing directions"):
        query_errors([1], np.zeros((2, 3)), [1], np.zeros((1, 3)), {})


def _square_box(K, centre_mm, half_mm):
    """Box of a fronto-parallel square: centre projection +- f * half / z (exact)."""
    u, v = (K @ centre_mm)[:2] / centre_mm[2]
    hx, hy = K[0, 0] * half_mm / centre_mm[2], K[1, 1] * half_mm / centre_mm[2]
    return np.array([u - hx, v - hy, 2 * hx, 2 * hy])


def test_projective_translation_exact_for_fronto_parallel_square():
    K_t = np.array([[560.0, 0, 112], [0, 560.0, 112], [0, 0, 1]])
    K_q = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    t_t = np.array([0.0, 0.0, 400.0])
    for t_q in ([30.0, -20.0, 800.0], [-100.0, 50.0, 650.0], [0.0, 0.0, 400.0]):
        t_q = np.array(t_q)
        got = projective_translation(t_t, K_t, _square_box(K_t, t_t, 40), K_q,
                                     _square_box(K_q, t_q, 40))
        # fx != fy in K_q: Eq. 8 uses the mean focal length, exact to ~0.2 % here
        np.testing.assert_allclose(got, t_q, rtol=3e-3, atol=0.5)


def test_projective_translation_template_off_axis():
    K = np.array([[500.0, 0, 64], [0, 500.0, 64], [0, 0, 1]])
    t_t, t_q = np.array([10.0, 5.0, 400.0]), np.array([-30.0, 12.0, 900.0])
    got = projective_translation(t_t, K, _square_box(K, t_t, 30), K, _square_box(K, t_q, 30))
    np.testing.assert_allclose(got, t_q, atol=1e-9)
    with pytest.raises(ValueError, match="degenerate"):
        projective_translation(t_t, K, [0, 0, 0, 0], K, [1, 1, 2, 2])


def test_bbox_of_mask_pixel_edges():
    m = np.zeros((10, 10), np.uint8)
    m[2:5, 3:9] = 1
    np.testing.assert_allclose(bbox_of_mask(m), [2.5, 1.5, 6, 3])
    with pytest.raises(ValueError, match="empty"):
        bbox_of_mask(np.zeros((3, 3)))
