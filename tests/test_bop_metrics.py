"""BOP's MSSD / MSPD and average recalls: known answers computed with bop_toolkit itself
(``pose_error.mssd`` / ``mspd`` and ``misc.get_symmetry_transformations`` at
``max_sym_disc_step`` 0.01, on the case built below), symmetry sets, recall thresholds and
properties (zero at the ground truth, invariance under a symmetry)."""

from __future__ import annotations

import numpy as np
import pytest

from matcher.evaluation.bop_metrics import (
    MSPD_THRESHOLDS_PX,
    MSSD_TAUS,
    average_recalls,
    bop_symmetries,
    mspd,
    mssd,
    recall,
)
from posekit.geometry.pose_error import axis_angle_matrix


def _rot(axis, deg) -> np.ndarray:
    return axis_angle_matrix(np.asarray(axis, float), np.deg2rad(deg))


def _sym4(R, t) -> list[float]:
    return np.r_[np.c_[R, t], [[0, 0, 0, 1]]].reshape(-1).tolist()


PTS = np.random.default_rng(7).uniform(-40, 40, (50, 3)).round(3)
R_GT = _rot([0.3, 1, 0.2], 40)
T_GT = np.array([10.0, -20.0, 600.0])
R_EST = R_GT @ _rot([0, 0, 1], 181) @ _rot([1, 0, 0], 2)
T_EST = T_GT + np.array([3.0, -2.0, 9.0])
K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
INFOS = {"none": {},
         "disc": {"symmetries_discrete": [_sym4(_rot([0, 0, 1], 180), [0, 0, 4])]},
         "cont": {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [1.0, 2.0, 0]}]},
         "both": {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
                  "symmetries_discrete": [_sym4(_rot([1, 0, 0], 180), [0, 0, 0])]}}
# bop_toolkit (thodan/bop_toolkit, pose_error.py / misc.py) on exactly this case:
# (number of symmetry transformations, MSSD mm, MSPD px)
BOP_TOOLKIT = {"none": (1, 94.26601387397685, 80.9054990193439),
               "disc": (2, 7.07703891326956, 2.830989565418171),
               "cont": (315, 12.431151415470952, 7.686513841690712),
               "both": (630, 10.670509359818727, 4.757974271440563)}


@pytest.mark.parametrize("name", sorted(INFOS))
def test_mssd_and_mspd_equal_bop_toolkit(name):
    syms = bop_symmetries(INFOS[name])
    count, e_mssd, e_mspd = BOP_TOOLKIT[name]
    assert len(syms[0]) == len(syms[1]) == count
    assert mssd(R_EST, T_EST, R_GT, T_GT, PTS, syms) == pytest.approx(e_mssd, rel=1e-9)
    assert mspd(R_EST, T_EST, R_GT, T_GT, K, PTS, syms) == pytest.approx(e_mspd, rel=1e-9)


def test_errors_vanish_at_the_ground_truth_and_its_symmetric_twins():
    syms = bop_symmetries(INFOS["disc"])
    assert mssd(R_GT, T_GT, R_GT, T_GT, PTS, syms) == pytest.approx(0, abs=1e-9)
    # the symmetric twin of the ground truth: R_g S_R, R_g S_t + t_g
    S_R, S_t = syms[0][1], syms[1][1]
    R_twin, t_twin = R_GT @ S_R, R_GT @ S_t + T_GT
    assert mssd(R_twin, t_twin, R_GT, T_GT, PTS, syms) == pytest.approx(0, abs=1e-9)
    assert mspd(R_twin, t_twin, R_GT, T_GT, K, PTS, syms) == pytest.approx(0, abs=1e-9)
    assert mssd(R_twin, t_twin, R_GT, T_GT, PTS, bop_symmetries({})) > 10


def test_a_pure_translation_gives_its_length_as_mssd():
    syms = bop_symmetries({})
    assert mssd(R_GT, T_GT + [0, 0, 12.5], R_GT, T_GT, PTS, syms) == pytest.approx(12.5)


def test_recall_is_strict_and_nan_is_a_miss():
    np.testing.assert_allclose(recall([0.05, 0.2, np.nan, 0.0], MSSD_TAUS)[[0, 1, 3]],
                               [0.25, 0.5, 0.5])
    assert len(MSSD_TAUS) == len(MSPD_THRESHOLDS_PX) == 10
    assert MSPD_THRESHOLDS_PX[0] == 5 and MSPD_THRESHOLDS_PX[-1] == 50


def test_average_recalls_normalise_by_diameter_and_image_width():
    # MSSD 0.12 of the diameter: correct for tau 0.15 .. 0.5 (8 of 10); MSPD 12 px in a
    # 320 px image is 24 px at 640: correct for 25 .. 50 (6 of 10)
    ar = average_recalls([12.0], [12.0], [100.0], [320])
    assert ar == {"AR_MSSD": pytest.approx(0.8), "AR_MSPD": pytest.approx(0.6)}
    ar = average_recalls([12.0, np.nan], [12.0, np.nan], [100.0, 100.0], [320, 320],
                         vsd=[[0.22] * 10, [np.nan] * 10])
    # VSD 0.22: correct for 0.25 .. 0.5 at every tau (6 of 10), one target of two
    assert ar["AR_VSD"] == pytest.approx(0.3) and ar["AR_MSSD"] == pytest.approx(0.4)
    assert ar["AR"] == pytest.approx(np.mean([0.3, 0.4, 0.3]))
