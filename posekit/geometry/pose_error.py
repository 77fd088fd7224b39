"""Pose errors: viewpoint angle of the paper (in-plane ignored), rotation geodesic, symmetries.

Conventions (the project's contract)
------------------------------------
* Poses are object-to-camera (R_m2c (..., 3, 3), t_m2c (..., 3) in mm, OpenCV camera). The
  viewing direction of a pose is ``C / |C|`` with ``C = -R.T @ t``, a unit vector in the object
  frame from the object origin to the camera.
* The paper's pose error (Acc15) is the angle between the predicted and ground-truth viewing
  directions; the in-plane rotation does not enter it.
* Symmetries use the BOP ``models_info`` form: ``{"symmetries_continuous": [{"axis": [x, y, z],
  "offset": [x, y, z]}], "symmetries_discrete": [[16 floats, row-major 4x4, mm]]}``; ``None`` or
  ``{}`` means no symmetry. Only the rotation part of a symmetry is used here: a symmetry S maps
  model points x -> S x, so poses R and R @ S show the same image, and the viewing direction
  of R @ S is ``S.T @ v``. The symmetric viewpoint error is ``min_S angle(v_pred, S.T @ v_gt)``.
* Continuous symmetries are handled in closed form: the minimum over rotations about a unit
  axis ``a`` of the angle between ``v_pred`` and the rotated ``v_gt`` is the difference of their
  polar angles about ``a``, ``|acos(v_pred . a) - acos(v_gt . a)|`` (no discretisation).
  Combined with discrete symmetries D (BOP composes S = R_cont @ D), the error is
  ``min_D min_a |polar_a(D @ v_pred) - polar_a(v_gt)|``.
* The reference code's symmetric branch compared a vector with itself (error always 0); this
  module does not reproduce that.
"""

from __future__ import annotations

import numpy as np

_NO_SYMMETRY: dict = {}


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def angle_deg(v1: np.ndarray, v2: np.ndarray) -> np.ndarray:
    """Angle between two directions, the project's one formula for it.

    Computed as ``atan2(|v1 x v2|, v1 . v2)``: unlike ``arccos`` of the cosine it keeps its
    relative precision near 0 and 180 deg (the cosine's rounding, 1e-16, alone moves ``arccos``
    by up to 1.5e-8 rad there), and it needs no normalisation, since scaling either vector
    scales both arguments alike.

    Parameters
    ----------
    v1, v2 : np.ndarray
        (..., 3) directions of any non-zero length, broadcast against each other over the
        leading axes (``angle_deg(a[:, None], b[None])`` is the (N, M) matrix of two sets).

    Returns
    -------
    np.ndarray
        (...) float64 angle in degrees, in [0, 180] (0 where a vector is zero).
    """
    v1, v2 = np.broadcast_arrays(np.asarray(v1, dtype=np.float64),
                                 np.asarray(v2, dtype=np.float64))
    sin = np.linalg.norm(np.cross(v1, v2), axis=-1)
    return np.rad2deg(np.arctan2(sin, np.sum(v1 * v2, axis=-1)))


def view_dir_from_pose(R_m2c: np.ndarray, t_m2c: np.ndarray) -> np.ndarray:
    """Viewing direction ``C / |C|``, ``C = -R.T @ t``, of object-to-camera poses.

    Parameters
    ----------
    R_m2c : np.ndarray
        (..., 3, 3) rotation.
    t_m2c : np.ndarray
        (..., 3) translation in mm (any unit; only its direction matters).

    Returns
    -------
    np.ndarray
        (..., 3) float64 unit vector, object frame.
    """
    R = np.asarray(R_m2c, dtype=np.float64)
    t = np.asarray(t_m2c, dtype=np.float64)
    C = -(np.swapaxes(R, -1, -2) @ t[..., None])[..., 0]
    return _unit(C)


def geodesic_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Rotation angle of ``R1.T @ R2``, i.e. ``acos((trace(R1.T @ R2) - 1) / 2)``.

    Computed as ``atan2(|skew part|, (trace - 1) / 2)``, equal to the clipped arccos for exact
    rotations but accurate for tiny angles.

    Parameters
    ----------
    R1, R2 : np.ndarray
        (..., 3, 3) rotations, broadcast against each other.

    Returns
    -------
    np.ndarray
        (...) float64 degrees in [0, 180].
    """
    D = np.swapaxes(np.asarray(R1, dtype=np.float64), -1, -2) @ np.asarray(R2, dtype=np.float64)
    cos = (np.trace(D, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack([D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0],
                     D[..., 1, 0] - D[..., 0, 1]], axis=-1)
    sin = np.linalg.norm(skew, axis=-1) / 2.0
    return np.rad2deg(np.arctan2(sin, np.clip(cos, -1.0, 1.0)))


def rotation_vector_matrix(w: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the rotation vector ``w`` (3,) (axis times angle, rad); identity
    for a zero vector."""
    w = np.asarray(w, dtype=np.float64)
    theta = float(np.linalg.norm(w))
    return np.eye(3) if theta < 1e-12 else axis_angle_matrix(w / theta, theta)


def axis_angle_matrix(axis: np.ndarray, angle_rad: np.ndarray | float) -> np.ndarray:
    """Rodrigues rotation about ``axis`` (right-hand rule).

    Parameters
    ----------
    axis : np.ndarray
        (3,) axis (normalised here).
    angle_rad : array_like
        (...) angles in radians.

    Returns
    -------
    np.ndarray
        (..., 3, 3) float64 rotations.
    """
    a = _unit(np.asarray(axis, dtype=np.float64))
    theta = np.asarray(angle_rad, dtype=np.float64)[..., None, None]
    Kx = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(theta) * Kx + (1.0 - np.cos(theta)) * (Kx @ Kx)


def _discrete_rotations(sym: dict) -> np.ndarray:
    """Identity followed by the rotation parts of the discrete symmetries, (K, 3, 3)."""
    mats = [np.eye(3)]
    for flat in sym.get("symmetries_discrete", []):
        T = np.asarray(flat, dtype=np.float64).reshape(4, 4)
        mats.append(T[:3, :3])
    return np.stack(mats)


def _continuous_axes(sym: dict) -> np.ndarray:
    """Unit axes of the continuous symmetries, (A, 3) (A may be 0)."""
    axes = [s["axis"] for s in sym.get("symmetries_continuous", [])]
    return _unit(np.asarray(axes, dtype=np.float64).reshape(-1, 3))


def symmetry_transforms(sym: dict | None, continuous_steps: int = 360) -> np.ndarray:
    """Rotation parts of an object's symmetry transformations, identity first.

    Follows bop_toolkit's ``get_symmetry_transformations``: every continuous symmetry is
    discretised into ``continuous_steps`` rotations ``k * 360 / continuous_steps`` deg about its
    axis, and each is composed with every discrete symmetry (identity included) as
    ``R_cont @ R_disc``. Unlike bop_toolkit, k starts at 0, so identity and the pure discrete
    symmetries are always in the set. Translations (offsets) are ignored.

    Parameters
    ----------
    sym : dict or None
        BOP ``models_info`` entry (only the symmetry keys are read).
    continuous_steps : int
        Steps per continuous symmetry, >= 1.

    Returns
    -------
    np.ndarray
        (K, 3, 3) float64 rotations; K = n_disc + 1 without continuous symmetries, else
        (n_disc + 1) * continuous_steps * n_cont.
    """
    if isinstance(continuous_steps, bool) or not isinstance(continuous_steps, int | np.integer) \
            or continuous_steps < 1:
        raise ValueError(f"continuous_steps must be an int >= 1, got {continuous_steps!r}")
    sym = sym or _NO_SYMMETRY
    discrete = _discrete_rotations(sym)
    axes = _continuous_axes(sym)
    if len(axes) == 0:
        return discrete
    angles = np.arange(continuous_steps) * (2.0 * np.pi / continuous_steps)
    cont = np.concatenate([axis_angle_matrix(a, angles) for a in axes])
    return (cont[:, None] @ discrete[None, :]).reshape(-1, 3, 3)


def viewpoint_error_deg(R_pred: np.ndarray, t_pred: np.ndarray, R_gt: np.ndarray,
                        t_gt: np.ndarray, sym: dict | None = None) -> np.ndarray:
    """The paper's pose error: angle between viewing directions, minimised over symmetries.

    Parameters
    ----------
    R_pred, R_gt : np.ndarray
        (..., 3, 3) object-to-camera rotations (broadcast against each other).
    t_pred, t_gt : np.ndarray
        (..., 3) translations in mm.
    sym : dict or None
        BOP ``models_info`` symmetry entry of the object (see module docstring).

    Returns
    -------
    np.ndarray
        (...) float64 degrees. Continuous symmetries are exact (closed form), not discretised.
    """
    v_pred = view_dir_from_pose(R_pred, t_pred)
    v_gt = view_dir_from_pose(R_gt, t_gt)
    return view_error_sym_deg(v_pred, v_gt, sym)


def view_error_sym_deg(v_pred: np.ndarray, v_gt: np.ndarray,
                       sym: dict | None = None) -> np.ndarray:
    """Symmetry-aware angle between viewing directions (see :func:`viewpoint_error_deg`).

    Parameters
    ----------
    v_pred, v_gt : np.ndarray
        (..., 3) viewing directions, object frame (normalised here, broadcast).
    sym : dict or None
        BOP ``models_info`` symmetry entry.

    Returns
    -------
    np.ndarray
        (...) float64 degrees.
    """
    sym = sym or _NO_SYMMETRY
    v_pred, v_gt = np.broadcast_arrays(_unit(np.asarray(v_pred, dtype=np.float64)),
                                       _unit(np.asarray(v_gt, dtype=np.float64)))
    discrete = _discrete_rotations(sym)
    axes = _continuous_axes(sym)
    # D @ v_pred for every discrete symmetry D: (K, ..., 3).
    pred_d = np.einsum("kij,...j->k...i", discrete, v_pred)
    if len(axes) == 0:
        err = angle_deg(pred_d, v_gt[None])
    else:  # polar angles about each axis (see the module docstring)
        err = np.stack([np.abs(angle_deg(pred_d, a) - angle_deg(v_gt, a)[None]) for a in axes])
    return err.reshape((-1,) + v_gt.shape[:-1]).min(axis=0)


def rotation_error_sym_deg(R_pred: np.ndarray, R_gt: np.ndarray, sym: dict | None = None,
                           continuous_steps: int = 360) -> np.ndarray:
    """Smallest geodesic angle between ``R_pred`` and ``R_gt @ S`` over the symmetries S.

    Parameters
    ----------
    R_pred, R_gt : np.ndarray
        (..., 3, 3) object-to-camera rotations (broadcast against each other).
    sym : dict or None
        BOP ``models_info`` symmetry entry.
    continuous_steps : int
        Discretisation of continuous symmetries (error overestimated by at most
        ``180 / continuous_steps`` deg).

    Returns
    -------
    np.ndarray
        (...) float64 degrees.
    """
    S = symmetry_transforms(sym, continuous_steps)
    R_pred = np.asarray(R_pred, dtype=np.float64)
    R_gt_s = np.asarray(R_gt, dtype=np.float64)[..., None, :, :] @ S
    return geodesic_deg(R_pred[..., None, :, :], R_gt_s).min(axis=-1)


def circular_diff_deg(a, b) -> np.ndarray:
    """The absolute difference of angles in degrees on the circle, in [0, 180] (in-plane
    rotations: 350 and 10 deg are 20 deg apart). Broadcasts."""
    d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)) % 360.0
    return np.minimum(d, 360.0 - d)
