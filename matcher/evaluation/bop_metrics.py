"""BOP's pose errors MSSD and MSPD, their recall curves and the average recalls (AR) of the BOP
challenge (Hodan et al., "BOP Challenge 2020 on 6D Object Localization", Sec. 2.2; the
definitions of bop_toolkit's ``pose_error.mssd`` / ``pose_error.mspd``,
``misc.get_symmetry_transformations`` and ``scripts/eval_bop19_pose.py``), in numpy.

Frames and units: poses are object-to-camera ``R_m2c`` (3, 3) and ``t_m2c`` (3,) in mm; model
points ``pts_mm`` (N, 3) in the object frame, mm; ``K`` (3, 3) in pixels.

- MSSD: ``min over symmetries S of max over points x of |R_e x + t_e - (R_g S_R x + R_g S_t +
  t_g)|`` (mm); correct when below ``tau * diameter``, tau in 0.05, 0.10, ..., 0.50.
- MSPD: the same with the 2D projections (px); the error is normalised to a 640 px wide image
  (``error * 640 / image_width``) and correct when below 5, 10, ..., 50 px.
- VSD (:mod:`matcher.evaluation.vsd`): ``delta`` 15 mm, tau 0.05 .. 0.5 of the diameter
  (``vsd_normalized_by_diameter``), correct when below 0.05, ..., 0.5: 10 x 10 recalls.
- AR_X: the mean of the recalls over X's thresholds; AR: the mean of AR_VSD, AR_MSSD, AR_MSPD.
  "Correct" is strict (``error < threshold``), as bop_toolkit's matching.

Symmetries (:func:`bop_symmetries`): the identity and every ``symmetries_discrete`` entry,
each composed with a continuous symmetry discretised into ``ceil(pi / max_sym_disc_step)``
rotations about its axis through its offset (``max_sym_disc_step`` 0.01 as BOP'19:
315 steps), exactly as bop_toolkit; translations (offsets) included, unlike
``posekit.geometry.pose_error.symmetry_transforms``, which serves rotation errors only.
"""

from __future__ import annotations

import numpy as np

from posekit.geometry.pose_error import axis_angle_matrix

MAX_SYM_DISC_STEP = 0.01
MSSD_TAUS = tuple(np.round(np.arange(0.05, 0.51, 0.05), 2))  # fractions of the diameter
MSPD_THRESHOLDS_PX = tuple(float(v) for v in np.arange(5, 51, 5))  # at 640 px image width
VSD_TAUS = MSSD_TAUS  # misalignment tolerances, fractions of the diameter
VSD_THRESHOLDS = MSSD_TAUS
VSD_DELTA_MM = 15.0
REFERENCE_WIDTH_PX = 640.0


def bop_symmetries(info: dict | None, max_sym_disc_step: float = MAX_SYM_DISC_STEP
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(R (S, 3, 3), t (S, 3) mm) of an object's symmetry transformations from its
    ``models_info`` entry; identity first."""
    info = info or {}
    R_d, t_d = [np.eye(3)], [np.zeros(3)]
    for flat in info.get("symmetries_discrete", []):
        T = np.asarray(flat, np.float64).reshape(4, 4)
        R_d.append(T[:3, :3])
        t_d.append(T[:3, 3])
    R_d, t_d = np.stack(R_d), np.stack(t_d)
    cont = info.get("symmetries_continuous", [])
    if not cont:
        return R_d, t_d
    steps = int(np.ceil(np.pi / max_sym_disc_step))
    angles = np.arange(steps) * (2.0 * np.pi / steps)
    R_c, t_c = [], []
    for sym in cont:
        offset = np.asarray(sym["offset"], np.float64).reshape(3)
        R = axis_angle_matrix(np.asarray(sym["axis"], np.float64), angles)
        R_c.append(R)
        t_c.append(offset - R @ offset)
    R_c, t_c = np.concatenate(R_c), np.concatenate(t_c)
    # every continuous step composed with every discrete one: R_c R_d, R_c t_d + t_c
    R = np.einsum("cij,djk->cdik", R_c, R_d).reshape(-1, 3, 3)
    t = (np.einsum("cij,dj->cdi", R_c, t_d) + t_c[:, None]).reshape(-1, 3)
    return R, t


def _gt_points(R_gt, t_gt, pts, syms) -> np.ndarray:
    """(S, N, 3) the model points at every symmetric variant of the ground-truth pose."""
    R_s, t_s = syms
    R = np.asarray(R_gt, np.float64) @ R_s  # (S, 3, 3)
    t = np.einsum("ij,sj->si", np.asarray(R_gt, np.float64), t_s) + np.asarray(t_gt).reshape(3)
    return np.einsum("sij,nj->sni", R, pts) + t[:, None]


def mssd(R_est, t_est, R_gt, t_gt, pts_mm, syms) -> float:
    """Maximum symmetry-aware surface distance, mm (``syms``: :func:`bop_symmetries`)."""
    pts = np.asarray(pts_mm, np.float64).reshape(-1, 3)
    est = pts @ np.asarray(R_est, np.float64).T + np.asarray(t_est).reshape(3)
    gt = _gt_points(R_gt, t_gt, pts, syms)
    return float(np.linalg.norm(gt - est[None], axis=-1).max(axis=1).min())


def _project(K, X) -> np.ndarray:
    uvw = X @ np.asarray(K, np.float64).T
    return uvw[..., :2] / uvw[..., 2:3]


def mspd(R_est, t_est, R_gt, t_gt, K, pts_mm, syms) -> float:
    """Maximum symmetry-aware projection distance, px of the image of ``K``."""
    pts = np.asarray(pts_mm, np.float64).reshape(-1, 3)
    est = _project(K, pts @ np.asarray(R_est, np.float64).T + np.asarray(t_est).reshape(3))
    gt = _project(K, _gt_points(R_gt, t_gt, pts, syms))
    return float(np.linalg.norm(gt - est[None], axis=-1).max(axis=1).min())


def recall(errors, thresholds) -> np.ndarray:
    """(T,) fraction of ``errors`` strictly below each threshold (NaN errors: never
    correct, e.g. a target without an estimate)."""
    e = np.asarray(errors, np.float64).reshape(-1)
    if e.size == 0:
        return np.full(len(thresholds), np.nan)
    e = np.where(np.isnan(e), np.inf, e)
    return np.array([(e < th).mean() for th in thresholds])


def average_recalls(mssd_mm, mspd_px, diameters_mm, image_widths_px, vsd=None) -> dict:
    """AR_MSSD, AR_MSPD (and AR_VSD and AR when ``vsd`` (Q, len(VSD_TAUS)) is given) of Q
    targets: one error per target (NaN: no estimate), its object's diameter and image width."""
    d = np.asarray(diameters_mm, np.float64)
    out = {"AR_MSSD": float(recall(np.asarray(mssd_mm) / d, MSSD_TAUS).mean()),
           "AR_MSPD": float(recall(np.asarray(mspd_px) * REFERENCE_WIDTH_PX
                                   / np.asarray(image_widths_px, np.float64),
                                   MSPD_THRESHOLDS_PX).mean())}
    if vsd is not None:
        v = np.asarray(vsd, np.float64).reshape(len(d), len(VSD_TAUS))
        out["AR_VSD"] = float(np.mean([recall(v[:, i], VSD_THRESHOLDS).mean()
                                       for i in range(len(VSD_TAUS))]))
        out["AR"] = float(np.mean([out["AR_VSD"], out["AR_MSSD"], out["AR_MSPD"]]))
    return out
