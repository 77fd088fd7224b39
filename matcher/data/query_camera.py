"""The camera that sees a query crop: what a renderer needs to draw the object at the GT pose.

A query row stores the crop's own intrinsics ``K`` and the object pose in the crop camera
(``R_m2c``, ``t_m2c``), so rendering the object's model with exactly these, at the crop's size,
reproduces the crop (same pixel-centre convention: integer centres). For virtual-box crops the
crop camera looks straight at the object origin (``t_m2c = (0, 0, d)``); the template of the
same viewpoint at the templates' distance is :func:`at_distance`, which keeps the box scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from template_bank.crops import template_K


@dataclass(frozen=True)
class RenderCamera:
    """Camera and pose for rendering one crop.

    Attributes
    ----------
    K : np.ndarray
        (3, 3) float64 intrinsics of the crop, px (integer pixel centres).
    R_m2c : np.ndarray
        (3, 3) float64 object-to-camera rotation, OpenCV camera (x right, y down, z forward).
    t_m2c : np.ndarray
        (3,) float64 object-to-camera translation, mm.
    image_hw : tuple of int
        (height, width) of the crop in pixels.
    """

    K: np.ndarray
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    image_hw: tuple[int, int]


def query_render_camera(bank, row: int) -> RenderCamera:
    """The render camera of row ``row`` of a query bank (``template_bank.Bank``)."""
    return RenderCamera(K=np.asarray(bank.read("K", int(row)), np.float64),
                        R_m2c=np.asarray(bank.read("R_m2c", int(row)), np.float64),
                        t_m2c=np.asarray(bank.read("t_m2c", int(row)), np.float64),
                        image_hw=tuple(int(v) for v in bank.image_size))


def at_distance(camera: RenderCamera, distance_mm: float = 400.0,
                box_side_mm: float = 200.0) -> RenderCamera:
    """The same viewpoint seen from ``distance_mm`` with the template crop's intrinsics.

    Only for virtual-box crops (object origin on the optical axis); the image equals the
    query crop up to perspective (the box of side ``box_side_mm`` spans the crop in both).

    Returns
    -------
    RenderCamera
        ``K = template_K(S, distance_mm, box_side_mm)``, same ``R_m2c``,
        ``t_m2c = (0, 0, distance_mm)``.
    """
    t = np.asarray(camera.t_m2c, np.float64)
    if np.abs(t[:2]).max() > 1e-6 * max(abs(t[2]), 1.0):
        raise ValueError(f"at_distance needs a virtual-box crop pose (t = (0, 0, d)), got t = "
                         f"{t.tolist()}")
    h, w = camera.image_hw
    if h != w:
        raise ValueError(f"virtual-box crops are square, got {h}x{w}")
    return RenderCamera(K=template_K(int(h), distance_mm, box_side_mm), R_m2c=camera.R_m2c,
                        t_m2c=np.array([0.0, 0.0, float(distance_mm)]), image_hw=(h, w))
