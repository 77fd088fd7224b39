"""OpenCV intrinsics K and object-to-camera poses -> a Blender camera, exactly.

Blender's camera model (``BKE_camera_params_compute_viewplane``, the same in Cycles and
Workbench) with ``sensor_fit = 'HORIZONTAL'`` gives, for an image of W x H pixels:

* ``fx = W * lens / sensor_width``; ``fy = fx * pixel_aspect_x / pixel_aspect_y`` (non-square
  pixels are how Blender expresses fx != fy);
* the principal point moves left by ``shift_x * W`` pixels and down by
  ``shift_y * W * pixel_aspect_y / pixel_aspect_x`` pixels from the image centre;
* Blender pixel i covers the continuous interval [i, i + 1] (centre i + 0.5), whereas the
  project's convention puts the centre of pixel u at u. The image centre is therefore W / 2 in
  Blender coordinates and (W - 1) / 2 in ours, and

      shift_x = ((W - 1) / 2 - cx) / W,    shift_y = (cy - (H - 1) / 2) * (asp_y / asp_x) / W.

A template crop (``cx = cy = (size - 1) / 2``) has zero shift. The pose is applied as the
camera's ``matrix_world`` from :func:`posekit.geometry.poses.blender_camera_matrix_world` with the
object at the world origin (world frame = object frame) and the scene in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posekit.geometry.poses import blender_camera_matrix_world

MM_TO_SCENE = 1e-3  # the Blender scene is in metres; poses and meshes are in mm
SENSOR_WIDTH_MM = 36.0  # arbitrary: only lens / sensor_width matters
CLIP_START_M = 1e-3
CLIP_END_M = 100.0


@dataclass(frozen=True)
class BlenderIntrinsics:
    """Blender camera and render settings equivalent to an OpenCV K (see module docstring)."""

    width: int
    height: int
    lens_mm: float
    sensor_width_mm: float
    shift_x: float
    shift_y: float
    pixel_aspect_x: float
    pixel_aspect_y: float


def intrinsics_from_K(K: np.ndarray, width: int, height: int) -> BlenderIntrinsics:
    """Blender camera parameters for intrinsics ``K`` (3, 3, px) of a ``width`` x ``height`` image.

    Raises ``ValueError`` for a K with skew or non-positive focal lengths.
    """
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0) or abs(K[0, 1]) > 1e-9 * fx:
        raise ValueError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                         f"got {K.tolist()}")
    # Blender wants aspect values >= 1: stretch the axis with the smaller focal length.
    asp_x, asp_y = (fy / fx, 1.0) if fy > fx else (1.0, fx / fy)
    return BlenderIntrinsics(
        width=int(width), height=int(height),
        lens_mm=float(fx * SENSOR_WIDTH_MM / width), sensor_width_mm=SENSOR_WIDTH_MM,
        shift_x=float(((width - 1) / 2.0 - cx) / width),
        shift_y=float((cy - (height - 1) / 2.0) * (asp_y / asp_x) / width),
        pixel_aspect_x=float(asp_x), pixel_aspect_y=float(asp_y))


def apply_intrinsics(scene, camera_object, K: np.ndarray, width: int, height: int) -> None:
    """Set the render size and ``camera_object``'s lens, sensor and shift from ``K``."""
    p = intrinsics_from_K(K, width, height)
    render = scene.render
    render.resolution_x, render.resolution_y = p.width, p.height
    render.resolution_percentage = 100
    render.pixel_aspect_x, render.pixel_aspect_y = p.pixel_aspect_x, p.pixel_aspect_y
    cam = camera_object.data
    cam.type = "PERSP"
    cam.lens_unit = "MILLIMETERS"
    cam.sensor_fit = "HORIZONTAL"
    cam.sensor_width = p.sensor_width_mm
    cam.lens = p.lens_mm
    cam.shift_x, cam.shift_y = p.shift_x, p.shift_y
    cam.clip_start, cam.clip_end = CLIP_START_M, CLIP_END_M


def apply_pose(camera_object, R_m2c: np.ndarray, t_m2c: np.ndarray) -> None:
    """Place the camera so that the object (at the world origin) has pose (R_m2c, t_m2c mm)."""
    import mathutils

    M = blender_camera_matrix_world(R_m2c, t_m2c, MM_TO_SCENE)
    camera_object.matrix_world = mathutils.Matrix(M.tolist())
