"""Visible Surface Discrepancy (VSD) pose error, with a numpy z-buffer depth renderer.

VSD (Hodan et al., ECCVW 2016; BOP, ECCV 2018) compares the object surface visible in the test
image at the estimated and at the ground-truth pose. With depth images ``D_est``, ``D_gt`` of the
model rendered at both poses and the test depth ``D_test``, the visibility masks are

* ``V_gt``: pixels where ``D_gt > 0`` and (``D_test == 0`` or ``D_gt <= D_test + delta``);
* ``V_est``: the same test for ``D_est``, or'ed with ``V_gt & (D_est > 0)`` (an estimate is not
  penalised for being hidden where the ground truth is visible, eq. 14 of the ECCVW paper);

and, with the "step" pixel cost,
``e = 1 - |{p in V_est & V_gt : |D_est(p) - D_gt(p)| < tau}| / |V_est | V_gt|``, in [0, 1].
This follows ``bop_toolkit_lib`` (``pose_error.vsd`` with ``cost_type="step"``, visibility mode
``"bop19"`` of ``visibility.estimate_visib_mask_gt`` / ``estimate_visib_mask_est``): missing test
depth counts as visible, and an empty union gives ``e = 1``. Unlike BOP 2019 the tolerance is not
normalised by the object diameter: ``tau`` and ``delta`` are in mm.

Units: all depths are z-depths in mm (0 = no data), poses ``X_cam = R_m2c @ X + t_m2c`` in mm,
OpenCV camera, integer pixel centres (``template_bank/SCHEMA.md``). bop_toolkit compares
*distances* along the pixel rays (depth times ``sqrt(1 + x^2 + y^2)``); :func:`vsd_error` does the
same when given ``K`` (as :func:`pose_vsd` does) and compares z-depths otherwise.

The T-LESS protocol of the paper (Nguyen et al., CVPR 2022, after Sundermeyer et al.):
``tau = 20 mm``, ``delta = 15 mm``, a pose is correct when ``e < 0.3`` (:func:`vsd_recall`), and
only objects with a visible fraction above 10 % are evaluated.

The depth images are rendered by the project's numpy rasteriser
(:func:`matcher.data.raster.render_depth_mm`), not by a third-party renderer: a pixel is covered
when its centre lies in the projected triangle, edges included, depth interpolated
perspective-correctly, nearest surface wins.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from matcher.data.raster import as_float, render_depth_mm


def _ray_scale(K: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(H, W) factor from z-depth to distance from the camera centre along the pixel ray."""
    v, u = np.mgrid[0:hw[0], 0:hw[1]].astype(np.float64)
    return np.sqrt(((u - K[0, 2]) / K[0, 0]) ** 2 + ((v - K[1, 2]) / K[1, 1]) ** 2 + 1.0)


def vsd_error(depth_est: np.ndarray, depth_gt: np.ndarray, depth_test: np.ndarray,
              delta_mm: float = 15.0, tau_mm: float = 20.0, *,
              K: np.ndarray | None = None) -> float:
    """Visible Surface Discrepancy with the step cost (module docstring), in [0, 1].

    Parameters
    ----------
    depth_est, depth_gt : np.ndarray
        (H, W) z-depth (mm, 0 = no surface) of the model rendered at the estimated and the
        ground-truth pose.
    depth_test : np.ndarray
        (H, W) z-depth of the test image, mm, 0 = missing (counted as visible, BOP 2019).
    delta_mm : float
        Visibility tolerance: a rendered pixel is visible when ``d <= d_test + delta``.
    tau_mm : float
        Misalignment tolerance: a pixel of the intersection matches when ``|d_est - d_gt| < tau``.
    K : np.ndarray, optional
        (3, 3) intrinsics. When given, depths are turned into distances along the pixel rays
        before the comparisons, as bop_toolkit does; otherwise z-depths are compared.

    Returns
    -------
    float
        1 - matching pixels / pixels of the union of the visibility masks; 1.0 when the union is
        empty (bop_toolkit's value).
    """
    d_est = np.asarray(depth_est, dtype=np.float64)
    if d_est.ndim != 2:
        raise ValueError(f"depth_est: expected an (H, W) image, got shape {d_est.shape}")
    d_gt = as_float("depth_gt", depth_gt, d_est.shape)
    d_test = as_float("depth_test", depth_test, d_est.shape)
    if not (delta_mm >= 0 and tau_mm > 0):
        raise ValueError(f"need delta_mm >= 0 and tau_mm > 0, got {delta_mm}, {tau_mm}")
    if K is not None:
        scale = _ray_scale(as_float("K", K, (3, 3)), d_est.shape)
        d_est, d_gt, d_test = d_est * scale, d_gt * scale, d_test * scale
    missing = d_test == 0
    visib_gt = (d_gt > 0) & (missing | (d_gt - d_test <= delta_mm))
    visib_est = (d_est > 0) & (missing | (d_est - d_test <= delta_mm) | visib_gt)
    union = int((visib_gt | visib_est).sum())
    if union == 0:
        return 1.0
    inter = visib_gt & visib_est
    good = int((np.abs(d_est[inter] - d_gt[inter]) < tau_mm).sum())
    return 1.0 - good / union


def vsd_recall(errors: Iterable[float] | np.ndarray, threshold: float = 0.3) -> float:
    """Fraction of VSD errors below ``threshold`` (strictly); 0.0 for no errors, NaN fails."""
    e = np.asarray(errors if isinstance(errors, np.ndarray) else list(errors), dtype=np.float64)
    e = e.ravel()
    return float((e < threshold).mean()) if e.size else 0.0


def pose_vsd(mesh_vertices_mm: np.ndarray, faces: np.ndarray, K: np.ndarray,
             R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray,
             depth_test: np.ndarray, image_hw: tuple[int, int], delta_mm: float = 15.0,
             tau_mm: float = 20.0) -> float:
    """VSD of an estimated pose: renders the model at both poses (:func:`render_depth_mm`) and
    calls :func:`vsd_error` with ``K`` (distances along the rays, as bop_toolkit).

    ``depth_test`` must be an (H, W) z-depth image in mm with ``(H, W) == image_hw``; poses are
    object-to-camera, mm.
    """
    hw = tuple(int(v) for v in image_hw)
    depth_test = np.asarray(depth_test, dtype=np.float64)
    if depth_test.shape != hw:
        raise ValueError(f"depth_test: expected shape {hw} (image_hw), got {depth_test.shape}")
    return float(pose_vsd_taus(mesh_vertices_mm, faces, K, R_est, t_est, R_gt, t_gt,
                               depth_test, hw, [tau_mm], delta_mm)[0])


def pose_vsd_taus(mesh_vertices_mm: np.ndarray, faces: np.ndarray, K: np.ndarray,
                  R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray,
                  depth_test: np.ndarray, image_hw: tuple[int, int], taus_mm,
                  delta_mm: float = 15.0) -> np.ndarray:
    """:func:`pose_vsd` at several tolerances ``taus_mm`` (BOP'19: 0.05-0.5 of the diameter),
    rendering the two depth images once; (len(taus_mm),) float64."""
    hw = tuple(int(v) for v in image_hw)
    d_est = render_depth_mm(mesh_vertices_mm, faces, K, R_est, t_est, hw)
    d_gt = render_depth_mm(mesh_vertices_mm, faces, K, R_gt, t_gt, hw)
    depth = np.asarray(depth_test, dtype=np.float64)
    return np.array([vsd_error(d_est, d_gt, depth, delta_mm, float(tau), K=K)
                     for tau in taus_mm])
