"""Pose from a retrieved template: rotation of the template, translation by projective distance.

Rotation: the retrieved template's ``R_m2c`` (its in-plane variant included), expressed in the
template's camera; for crops made with the same geometry (the LINEMOD virtual-box crop, or a
T-LESS box crop) this is the query crop camera's rotation.

Translation (supplementary Eqs. 8-10, after Sundermeyer et al., AAE Sec. 3.6.2):

    t_q,z  = t_t,z * (|bb_t| / |bb_q|) * (f_q / f_t)                      (Eq. 8)
    dt     = t_q,z * K_q^-1 bb_q,c  -  t_t,z * K_t^-1 bb_t,c                (Eq. 9)
    t_q    = t_t + dt                                                     (Eq. 10)

``|bb|`` is the box diagonal in pixels, ``bb_c = (u, v, 1)`` its centre, f the focal length
(mean of fx, fy). The paper takes ``t_t = (0, 0, t_t,z)`` (the template's object centre on the
optical axis); we use the template's stored ``t_m2c``, which equals that for our templates and
stays correct for any template. Boxes are ``(x, y, w, h)`` in pixels of the respective image,
with integer pixel centres: a box of the pixels ``x0..x1`` spans ``x0 - 0.5 .. x1 + 0.5``.
"""

from __future__ import annotations

import numpy as np

from posekit.geometry.crops import mask_box


def edge_box(bop_box) -> np.ndarray:
    """A BOP box (x, y, w, h: pixels x .. x + w - 1, e.g. a detector's) in the pixel-edge
    coordinates of this module, ``(x - 0.5, y - 0.5, w, h)`` float64, so that ``x + w / 2`` is
    its centre in pixel-centre coordinates."""
    return np.asarray(bop_box, np.float64).reshape(4) - np.array([0.5, 0.5, 0.0, 0.0])


def bbox_of_mask(mask: np.ndarray) -> np.ndarray:
    """``(x, y, w, h)`` float64 of the pixels of a 0/1 mask in pixel-edge coordinates: the
    :func:`edge_box` of :func:`posekit.geometry.crops.mask_box`."""
    return edge_box(mask_box(mask))


def _centre_h(bb: np.ndarray) -> np.ndarray:
    return np.array([bb[0] + bb[2] / 2.0, bb[1] + bb[3] / 2.0, 1.0])


def projective_translation(t_t: np.ndarray, K_t: np.ndarray, bb_t: np.ndarray,
                           K_q: np.ndarray, bb_q: np.ndarray) -> np.ndarray:
    """Query translation ``t_m2c`` (3,) mm from the template's ``t_t`` (3,) mm, intrinsics
    ``K_t``/``K_q`` (3, 3) px and boxes ``bb_t``/``bb_q`` (x, y, w, h) px (Eqs. 8-10)."""
    t_t, K_t, K_q = (np.asarray(a, np.float64) for a in (t_t, K_t, K_q))
    bb_t, bb_q = np.asarray(bb_t, np.float64), np.asarray(bb_q, np.float64)
    diag_t, diag_q = np.hypot(bb_t[2], bb_t[3]), np.hypot(bb_q[2], bb_q[3])
    if diag_q <= 0 or diag_t <= 0:
        raise ValueError(f"degenerate box: template {bb_t.tolist()}, query {bb_q.tolist()}")
    f_t = (K_t[0, 0] + K_t[1, 1]) / 2.0
    f_q = (K_q[0, 0] + K_q[1, 1]) / 2.0
    tz_q = t_t[2] * diag_t / diag_q * f_q / f_t
    delta = tz_q * np.linalg.solve(K_q, _centre_h(bb_q)) - t_t[2] * np.linalg.solve(
        K_t, _centre_h(bb_t))
    return t_t + delta
