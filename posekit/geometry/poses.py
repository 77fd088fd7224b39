"""Pose geometry: look-at templates, in-plane rotation, projection, OpenCV <-> Blender cameras.

Conventions (the project's contract)
------------------------------------
* Poses are object-to-camera: ``X_cam = R_m2c @ X_obj + t_m2c``, R_m2c (3, 3) float64, t_m2c (3,)
  float64 in mm, OpenCV camera frame (x right, y down, z forward). Batched arrays put the pose
  axes last: R (..., 3, 3), t (..., 3).
* Camera centre in the object frame ``C = -R_m2c.T @ t_m2c``; viewing direction ``C / |C|``.
* Look-at templates (:func:`look_at`) use world up = object +z: at in-plane 0 the object's +z
  axis points up in the image. At the poles, where up is parallel to the ray, the camera x axis
  is the object's -x axis (both poles), as in the reference's viewpoint files.
* In-plane angle ``theta`` (degrees): the image is rotated counter-clockwise by ``theta`` as
  displayed (y down) about the principal point, as ``cv2.getRotationMatrix2D(c, theta, 1)``
  does. The pose becomes ``R' = Rz(-theta) @ R``, ``t' = Rz(-theta) @ t`` with
  ``Rz(a) = [[cos a, -sin a, 0], [sin a, cos a, 0], [0, 0, 1]]`` (same as the reference). The
  equivalence with the image rotation is exact only when fx == fy and the rotation centre is
  the principal point.
* Pixel centres: integer pixel (u, v) has its centre at (u, v) (OpenCV / BOP).
* Blender cameras look down their -z axis with +y up: Blender camera axes = ``F @`` OpenCV
  camera axes with ``F = diag(1, -1, -1)``. ``matrix_world`` of a Blender camera is its
  camera-to-world transform; here "world" is the object frame.
"""

from __future__ import annotations

import numpy as np

_POLE_EPS = 1e-8
_UP = np.array([0.0, 0.0, 1.0])
_POLE_X = np.array([-1.0, 0.0, 0.0])
F_BLENDER = np.diag([1.0, -1.0, -1.0])
F_BLENDER.flags.writeable = False


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _swap(R: np.ndarray) -> np.ndarray:
    return np.swapaxes(R, -1, -2)


def look_at(view_dir: np.ndarray, distance_mm: float = 400.0) -> tuple[np.ndarray, np.ndarray]:
    """Object-to-camera pose of a camera at ``distance_mm * view_dir`` looking at the origin.

    Parameters
    ----------
    view_dir : np.ndarray
        (N, 3) or (3,) direction from object origin to camera, object frame (normalised here).
    distance_mm : float
        Camera-to-origin distance in mm.

    Returns
    -------
    R_m2c : np.ndarray
        (N, 3, 3) or (3, 3) float64. Rows are the camera axes in the object frame:
        ``z = -view_dir``, ``x = normalize(z x [0, 0, 1])`` (``[-1, 0, 0]`` at the poles),
        ``y = z x x``.
    t_m2c : np.ndarray
        (N, 3) or (3,) float64 mm, ``(0, 0, distance_mm)``.
    """
    view_dir = np.asarray(view_dir, dtype=np.float64)
    z = -_unit(view_dir)
    x = np.cross(z, _UP)
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    pole = norm < _POLE_EPS
    # Near a pole, -x of the object made exactly perpendicular to the ray (at the pole itself the
    # projection changes nothing), so R stays orthonormal for directions within 1e-8 of it.
    with np.errstate(invalid="ignore", divide="ignore"):  # non-pole rows may divide by 0
        pole_x = _unit(_POLE_X - np.sum(_POLE_X * z, axis=-1, keepdims=True) * z)
    x = np.where(pole, pole_x, x / np.where(pole, 1.0, norm))
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=-2)
    t = np.zeros(view_dir.shape, dtype=np.float64)
    t[..., 2] = distance_mm
    return R, t


def rot_z(angle_deg: np.ndarray | float) -> np.ndarray:
    """Rotation about z by ``angle_deg`` (counter-clockwise from +x towards +y).

    Parameters
    ----------
    angle_deg : array_like
        (...) angles in degrees.

    Returns
    -------
    np.ndarray
        (..., 3, 3) float64 ``[[c, -s, 0], [s, c, 0], [0, 0, 1]]``.
    """
    a = np.deg2rad(np.asarray(angle_deg, dtype=np.float64))
    c, s = np.cos(a), np.sin(a)
    zero, one = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, zero], -1), np.stack([s, c, zero], -1),
                     np.stack([zero, zero, one], -1)], -2)


def apply_inplane(R_m2c: np.ndarray, t_m2c: np.ndarray,
                  inplane_deg: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Pose seen after rotating the image counter-clockwise by ``inplane_deg`` (as displayed).

    Parameters
    ----------
    R_m2c : np.ndarray
        (..., 3, 3) object-to-camera rotation.
    t_m2c : np.ndarray
        (..., 3) translation in mm.
    inplane_deg : array_like
        (...) in-plane angles in degrees; broadcast against the pose batch.

    Returns
    -------
    R_m2c, t_m2c : np.ndarray
        ``Rz(-inplane) @ R`` (..., 3, 3) and ``Rz(-inplane) @ t`` (..., 3), float64.
    """
    Rz = rot_z(-np.asarray(inplane_deg, dtype=np.float64))
    R_out = Rz @ np.asarray(R_m2c, dtype=np.float64)
    t_out = (Rz @ np.asarray(t_m2c, dtype=np.float64)[..., None])[..., 0]
    return R_out, t_out


def inplane_image_rotation_2x3(theta_deg: float, center_xy: tuple[float, float]) -> np.ndarray:
    """2x3 affine of the image rotation that matches :func:`apply_inplane` (no OpenCV needed).

    Same matrix as ``cv2.getRotationMatrix2D(center_xy, theta_deg, 1.0)``: counter-clockwise by
    ``theta_deg`` as displayed (y down) about ``center_xy``.

    Parameters
    ----------
    theta_deg : float
        In-plane angle in degrees.
    center_xy : (float, float)
        Rotation centre (u, v) in pixels (pixel-centre convention); use the principal point.

    Returns
    -------
    np.ndarray
        (2, 3) float64 mapping (u, v, 1) to the rotated image's (u', v').
    """
    a = np.deg2rad(float(theta_deg))
    alpha, beta = np.cos(a), np.sin(a)
    cx, cy = float(center_xy[0]), float(center_xy[1])
    return np.array([[alpha, beta, (1.0 - alpha) * cx - beta * cy],
                     [-beta, alpha, beta * cx + (1.0 - alpha) * cy]])


def transform(R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply a rigid transform to points: ``X @ R.T + t``.

    Parameters
    ----------
    R : np.ndarray
        (..., 3, 3) rotation.
    t : np.ndarray
        (..., 3) translation (same length unit as X, e.g. mm).
    X : np.ndarray
        (..., N, 3) points.

    Returns
    -------
    np.ndarray
        (..., N, 3) float64 transformed points.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    return np.asarray(X, dtype=np.float64) @ _swap(R) + t[..., None, :]


def project(K: np.ndarray, X_cam: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-frame points (pixel-centre convention).

    Parameters
    ----------
    K : np.ndarray
        (3, 3) intrinsics in pixels.
    X_cam : np.ndarray
        (N, 3) points in the OpenCV camera frame (mm), z > 0.

    Returns
    -------
    np.ndarray
        (N, 2) float64 pixel coordinates (u, v).
    """
    x = np.asarray(X_cam, dtype=np.float64) @ np.asarray(K, dtype=np.float64).T
    return x[..., :2] / x[..., 2:3]


def unproject(K: np.ndarray, uv: np.ndarray, depth_mm: np.ndarray) -> np.ndarray:
    """Back-project pixels at given z-depths (inverse of :func:`project`).

    Parameters
    ----------
    K : np.ndarray
        (3, 3) intrinsics in pixels.
    uv : np.ndarray
        (N, 2) pixel coordinates.
    depth_mm : np.ndarray
        (N,) z-depth along the optical axis in mm (not the ray length).

    Returns
    -------
    np.ndarray
        (N, 3) float64 camera-frame points in mm.
    """
    uv = np.asarray(uv, dtype=np.float64)
    uv1 = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
    rays = uv1 @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T
    return rays / rays[..., 2:3] * np.asarray(depth_mm, dtype=np.float64)[..., None]


def opencv_to_blender_pose(R_m2c: np.ndarray, t_m2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Express an object-to-camera pose in the other camera's axes (OpenCV <-> Blender).

    The map is ``(F @ R, F @ t)`` with ``F = diag(1, -1, -1)``; it is its own inverse, so the
    same call converts a Blender-axes pose back to OpenCV.

    Parameters
    ----------
    R_m2c : np.ndarray
        (..., 3, 3) rotation.
    t_m2c : np.ndarray
        (..., 3) translation (unit unchanged).

    Returns
    -------
    R, t : np.ndarray
        (..., 3, 3) and (..., 3) float64.
    """
    R = np.asarray(R_m2c, dtype=np.float64)
    t = np.asarray(t_m2c, dtype=np.float64)
    return F_BLENDER @ R, t * np.diag(F_BLENDER)


def blender_camera_matrix_world(R_m2c: np.ndarray, t_m2c: np.ndarray,
                                scale: float = 1.0) -> np.ndarray:
    """Blender camera ``matrix_world`` (camera-to-object 4x4) for an OpenCV pose.

    Parameters
    ----------
    R_m2c : np.ndarray
        (..., 3, 3) object-to-camera rotation, OpenCV camera axes.
    t_m2c : np.ndarray
        (..., 3) translation in mm (or any unit).
    scale : float
        Factor applied to the translation, e.g. 0.001 for a mm pose in a metre scene.

    Returns
    -------
    np.ndarray
        (..., 4, 4) float64 ``[[R_b.T, -R_b.T @ t_b * scale], [0, 0, 0, 1]]`` where
        ``(R_b, t_b) = opencv_to_blender_pose(R_m2c, t_m2c)``; its translation is the camera
        centre ``C * scale``.
    """
    R_b, t_b = opencv_to_blender_pose(R_m2c, t_m2c)
    R_c2w = _swap(R_b)
    M = np.zeros(R_b.shape[:-2] + (4, 4))
    M[..., :3, :3] = R_c2w
    M[..., :3, 3] = -(R_c2w @ t_b[..., None])[..., 0] * scale
    M[..., 3, 3] = 1.0
    return M


def pose_from_blender_matrix_world(M: np.ndarray,
                                   scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`blender_camera_matrix_world`.

    Parameters
    ----------
    M : np.ndarray
        (..., 4, 4) camera ``matrix_world`` (rigid: no scale or shear in the 3x3 block).
    scale : float
        The factor used to build M; the translation is divided by it.

    Returns
    -------
    R_m2c, t_m2c : np.ndarray
        (..., 3, 3) and (..., 3) float64 object-to-camera pose, OpenCV camera axes.
    """
    M = np.asarray(M, dtype=np.float64)
    R_b = _swap(M[..., :3, :3])
    t_b = -(R_b @ (M[..., :3, 3] / scale)[..., None])[..., 0]
    return opencv_to_blender_pose(R_b, t_b)


def is_rotation(R: np.ndarray, atol: float = 1e-6) -> np.ndarray:
    """Whether each matrix is a proper rotation (orthonormal with determinant +1).

    Parameters
    ----------
    R : np.ndarray
        (..., 3, 3) matrices.
    atol : float
        Absolute tolerance on ``R.T @ R - I`` entries and on ``det - 1``.

    Returns
    -------
    np.ndarray
        (...) bool.
    """
    R = np.asarray(R, dtype=np.float64)
    orthonormal = np.all(np.abs(_swap(R) @ R - np.eye(3)) <= atol, axis=(-2, -1))
    return orthonormal & (np.abs(np.linalg.det(R) - 1.0) <= atol)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions (w, x, y, z).

    Parameters
    ----------
    q : np.ndarray
        (..., 4) quaternions, scalar first (normalised here).

    Returns
    -------
    np.ndarray
        (..., 3, 3) float64 rotations.
    """
    w, x, y, z = np.moveaxis(_unit(np.asarray(q, dtype=np.float64)), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """Rotations drawn uniformly (Haar measure) from normalised Gaussian quaternions.

    Parameters
    ----------
    n : int
        Number of rotations.
    rng : np.random.Generator
        Source of randomness.

    Returns
    -------
    np.ndarray
        (n, 3, 3) float64.
    """
    return quaternion_to_matrix(rng.standard_normal((n, 4)))
